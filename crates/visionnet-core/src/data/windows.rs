//! The window protocol of SPEC §1 (Social-GAN: `min_ped = 1`, `num_peds > min_ped`).
//!
//! A window is `t_pred` consecutive unique frame ids of one file (gaps in the ids are not
//! checked); its agents are those present in all of them, in increasing id order; it counts
//! only with at least 2 agents, and each agent is a target in turn. At predict time only the
//! `t_obs` observed frames are needed: see [`observation`].

use super::agent_id::AgentId;
use super::history::AgentHistory;
use super::tracks::Tracks;
use crate::error::{Error, Result};

/// One window: its frame ids and, per agent, all `t_pred` positions.
#[derive(Debug, Clone)]
pub struct Window {
    /// Index of the first frame among the file's unique frames.
    pub start: usize,
    /// The `t_pred` frame ids.
    pub frames: Vec<i64>,
    /// Agent ids, increasing.
    pub agent_ids: Vec<AgentId>,
    /// Agent widths in metres (the file's, else `default_width`).
    pub widths: Vec<f64>,
    /// `positions[a][t]`: world position of agent `a` at step `t`.
    pub positions: Vec<Vec<[f64; 2]>>,
}

impl Window {
    /// The observed histories (first `t_obs` steps) of every agent, in agent order.
    pub fn histories(&self, t_obs: usize) -> Vec<AgentHistory> {
        self.agent_ids
            .iter()
            .zip(&self.widths)
            .zip(&self.positions)
            .map(|((id, &width), p)| AgentHistory {
                id: id.clone(),
                positions: p[..t_obs].to_vec(),
                width,
            })
            .collect()
    }

    /// The future positions (steps `t_obs..`) of every agent, in agent order.
    pub fn futures(&self, t_obs: usize) -> Vec<Vec<[f64; 2]>> {
        self.positions.iter().map(|p| p[t_obs..].to_vec()).collect()
    }
}

/// Width of `agent` in the `k`-th frame, else the default.
fn width_at(tracks: &Tracks, k: usize, agent: &AgentId, default_width: f64) -> f64 {
    tracks
        .point(k, agent)
        .and_then(|p| p.width)
        .unwrap_or(default_width)
}

/// Windows of `t_pred` consecutive unique frames starting every `stride` frames, keeping those
/// with at least 2 agents present throughout.
pub fn windows(tracks: &Tracks, t_pred: usize, stride: usize, default_width: f64) -> Vec<Window> {
    let n = tracks.frames.len();
    let mut out = Vec::new();
    if t_pred == 0 || n < t_pred {
        return out;
    }
    let stride = stride.max(1);
    for start in (0..=n - t_pred).step_by(stride) {
        let mut agent_ids = Vec::new();
        let mut positions = Vec::new();
        for p in tracks.frame_points(start) {
            if let Some(track) = tracks.positions(&p.agent_id, start..start + t_pred) {
                agent_ids.push(p.agent_id.clone());
                positions.push(track);
            }
        }
        if agent_ids.len() < 2 {
            continue;
        }
        let widths = agent_ids
            .iter()
            .map(|a| width_at(tracks, start + t_pred - 1, a, default_width))
            .collect();
        out.push(Window {
            start,
            frames: tracks.frames[start..start + t_pred].to_vec(),
            agent_ids,
            widths,
            positions,
        });
    }
    out
}

/// The predict-time observation: `t_obs` consecutive unique frames and every agent seen in
/// all of them.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Index of the first observed frame among the file's unique frames.
    pub start: usize,
    /// The `t_obs` observed frame ids.
    pub frames: Vec<i64>,
    /// The agents seen in every observed frame, increasing id.
    pub agents: Vec<AgentHistory>,
    /// Agents seen in some but not all observed frames, skipped.
    pub skipped: Vec<AgentId>,
}

/// The observation of the `t_obs` unique frames ending at frame id `at` (the last `t_obs`
/// frames of the file when `None`).
pub fn observation(
    tracks: &Tracks,
    t_obs: usize,
    at: Option<i64>,
    default_width: f64,
) -> Result<Observation> {
    let fail = |reason: String| Error::Tracks {
        file: tracks.name.clone(),
        reason,
    };
    let end = match at {
        None => tracks.frames.len(),
        Some(frame) => {
            tracks
                .frame_index(frame)
                .ok_or_else(|| fail(format!("frame {frame} does not occur in the file")))?
                + 1
        }
    };
    if end < t_obs {
        return Err(fail(format!(
            "{} unique frame(s) up to {}, {} needed",
            end,
            at.map_or("the end".to_string(), |f| format!("frame {f}")),
            t_obs
        )));
    }
    let start = end - t_obs;
    let mut ids: Vec<&AgentId> = (start..end)
        .flat_map(|k| tracks.frame_points(k).iter().map(|p| &p.agent_id))
        .collect();
    ids.sort_unstable();
    ids.dedup();
    let mut agents = Vec::new();
    let mut skipped = Vec::new();
    for id in ids {
        match tracks.positions(id, start..end) {
            Some(positions) => agents.push(AgentHistory {
                id: id.clone(),
                positions,
                width: width_at(tracks, end - 1, id, default_width),
            }),
            None => skipped.push(id.clone()),
        }
    }
    if agents.is_empty() {
        return Err(fail(format!(
            "no agent is seen in all {} frames {}..={}",
            t_obs,
            tracks.frames[start],
            tracks.frames[end - 1]
        )));
    }
    Ok(Observation {
        start,
        frames: tracks.frames[start..end].to_vec(),
        agents,
        skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::parse_tracks;

    fn ids(n: &[i64]) -> Vec<AgentId> {
        n.iter().map(|&n| AgentId::Number(n)).collect()
    }

    fn demo() -> Tracks {
        // agent 1 in frames 0..25, agent 2 in 0..20, agent 3 in 5..25
        let mut text = String::new();
        for f in 0..25 {
            text += &format!("{} 1 {} 0\n", f * 10, f);
            if f < 20 {
                text += &format!("{} 2 {} 1\n", f * 10, f);
            }
            if f >= 5 {
                text += &format!("{} 3 {} 2\n", f * 10, f);
            }
        }
        parse_tracks(&text, "demo").unwrap()
    }

    #[test]
    fn windows_need_two_agents_present_throughout() {
        let t = demo();
        let w = windows(&t, 20, 1, 0.5);
        // start 0: agents 1, 2; starts 1..4: only agent 1 (2 leaves, 3 not yet); start 5: 1, 3.
        let starts: Vec<_> = w.iter().map(|w| w.start).collect();
        assert_eq!(starts, vec![0, 5]);
        assert_eq!(w[0].agent_ids, ids(&[1, 2]));
        assert_eq!(w[1].agent_ids, ids(&[1, 3]));
        assert_eq!(w[1].frames[0], 50);
        assert_eq!(w[0].histories(8)[1].positions[7], [7.0, 1.0]);
        assert_eq!(w[0].futures(8)[0][0], [8.0, 0.0]);
        assert_eq!(windows(&t, 20, 5, 0.5).len(), 2);
        assert_eq!(windows(&t, 20, 2, 0.5).len(), 1);
    }

    #[test]
    fn observation_skips_partial_agents() {
        let t = demo();
        let o = observation(&t, 8, None, 0.5).unwrap();
        assert_eq!(o.frames[0], 170);
        assert_eq!(
            o.agents.iter().map(|a| a.id.clone()).collect::<Vec<_>>(),
            ids(&[1, 3])
        );
        assert_eq!(o.skipped, ids(&[2]));
        let o = observation(&t, 8, Some(70), 0.5).unwrap();
        assert_eq!(o.agents.len(), 2);
        assert_eq!(o.skipped, ids(&[3]));
        assert!(observation(&t, 8, Some(60), 0.5).is_err());
        assert!(observation(&t, 8, Some(65), 0.5).is_err());
    }
}
