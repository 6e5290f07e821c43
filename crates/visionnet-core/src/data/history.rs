//! What the model observes of one agent: its id, its last `T_obs` positions and its width.

use super::agent_id::AgentId;

/// The observed track of one agent.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentHistory {
    /// Agent id from the tracks file.
    pub id: AgentId,
    /// `T_obs` world positions, oldest first.
    pub positions: Vec<[f64; 2]>,
    /// Width in metres (B-DIS).
    pub width: f64,
}
