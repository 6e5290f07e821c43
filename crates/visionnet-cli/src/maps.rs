//! `visionnet predict --maps FILE`: every agent's predicted maps as a safetensors file, with
//! where each map lies in the world in its metadata (all values JSON text):
//!
//! - tensor `probability` `[N, T, H, W]` f32: the softmax of each step's map, a probability
//!   per cell summing to 1 over a map (what the decoder reads);
//! - `format` (`visionnet-maps`), `format_version` (`1`);
//! - `agent_ids` `[N]`, `predicted_frames` `[T]`;
//! - `origin` `[N][T][2]`: the world position of map `(i, t)`'s local origin (the target's
//!   last observed position, moved on along the constant-velocity step for maps anchored on
//!   it); `heading` `[N]`: the angle (radians, from world x) of the local x axis;
//! - `cell_m`, `grid` (`H = W`), `x_min`, `y_min`: the local x of row `h`'s centre is
//!   `x_min + (h + 0.5) * cell_m`, the local y of column `w`'s centre `y_min + (w + 0.5) *
//!   cell_m`, and a local point `(x, y)` is at world `origin + (x cos - y sin, x sin + y cos)`
//!   of `heading`.

use std::collections::HashMap;

use anyhow::anyhow;
use ndarray::ArrayView4;
use visionnet_core::data::AgentId;
use visionnet_core::frame::{Grid, TargetFrame};
use visionnet_core::Config;

use crate::common::Failure;

/// The bytes of the `--maps` file (module note).
pub fn maps_file(
    config: &Config,
    probability: ArrayView4<f32>,
    frames: &[TargetFrame],
    ids: &[&AgentId],
    predicted_frames: &[serde_json::Value],
) -> Result<Vec<u8>, Failure> {
    let (n, t, h, w) = probability.dim();
    let grid = Grid::future(config);
    let origin: Vec<Vec<[f64; 2]>> = frames
        .iter()
        .map(|f| (0..t).map(|s| f.future_to_world(s, [0.0, 0.0])).collect())
        .collect();
    let heading: Vec<f64> = frames.iter().map(|f| f.heading).collect();
    let text = |v: serde_json::Value| v.to_string();
    let metadata: HashMap<String, String> = [
        ("format", text("visionnet-maps".into())),
        ("format_version", "1".to_string()),
        ("agent_ids", text(serde_json::json!(ids))),
        (
            "predicted_frames",
            text(serde_json::json!(predicted_frames)),
        ),
        ("origin", text(serde_json::json!(origin))),
        ("heading", text(serde_json::json!(heading))),
        ("cell_m", text(serde_json::json!(grid.cell))),
        ("grid", text(serde_json::json!(grid.size))),
        ("x_min", text(serde_json::json!(grid.x_min))),
        ("y_min", text(serde_json::json!(grid.y_min))),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let data: Vec<u8> = probability.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![n, t, h, w], &data)
            .map_err(|e| Failure::from(anyhow!("--maps: {e}")))?;
    safetensors::tensor::serialize([("probability", view)], Some(metadata))
        .map_err(|e| Failure::from(anyhow!("--maps: {e}")))
}
