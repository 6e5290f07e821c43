//! `predict --render`: one PNG per target, drawn pixel by pixel in the target's frame
//! (forward = up, the target's left = left).
//!
//! Layout, top to bottom:
//! 1. the scene: grid outline, other agents' observed tracks (grey), the target's observed
//!    track (blue), its prediction (red) and, when known, its ground truth (green);
//! 2. predicted OGMs at every other future step (2, 4, ..., T), each scaled to its own range,
//!    with the decoded position marked in red;
//! 3. the filtered GDAS `M_c * D` at the same steps (when the model has an interaction net);
//! 4. the ground-truth OGMs at the same steps (when the file holds the future frames).

use anyhow::Context;
use ndarray::{s, ArrayView2};
use visionnet_core::frame::{Grid, TargetFrame};
use visionnet_core::model::Outputs;
use visionnet_core::scene::{build_ground_truth, AgentHistory};
use visionnet_core::Config;

/// Everything needed to draw one target.
pub struct RenderTarget<'a> {
    pub config: &'a Config,
    pub index: usize,
    pub agents: &'a [AgentHistory],
    pub frame: &'a TargetFrame,
    pub predicted: &'a [[f64; 2]],
    pub truth: Option<&'a [[f64; 2]]>,
    pub outputs: &'a Outputs,
}

const GAP: usize = 4;
const BACKGROUND: [u8; 3] = [255, 255, 255];
const BLUE: [u8; 3] = [40, 90, 220];
const RED: [u8; 3] = [220, 40, 40];
const GREEN: [u8; 3] = [30, 160, 60];
const GREY: [u8; 3] = [150, 150, 150];

struct Image {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
    /// Drawing is limited to this pixel box `(x0, y0, x1, y1)`, exclusive ends.
    clip: (i64, i64, i64, i64),
}

impl Image {
    fn new(width: usize, height: usize) -> Self {
        let mut rgb = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            rgb.extend_from_slice(&BACKGROUND);
        }
        Self {
            width,
            height,
            rgb,
            clip: (0, 0, width as i64, height as i64),
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        let (x0, y0, x1, y1) = self.clip;
        if x >= x0.max(0)
            && y >= y0.max(0)
            && x < x1.min(self.width as i64)
            && y < y1.min(self.height as i64)
        {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    fn dot(&mut self, x: i64, y: i64, r: i64, c: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                self.set(x + dx, y + dy, c);
            }
        }
    }

    fn line(&mut self, a: (i64, i64), b: (i64, i64), c: [u8; 3]) {
        let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).clamp(1, 10_000);
        for k in 0..=steps {
            let x = a.0 + (b.0 - a.0) * k / steps;
            let y = a.1 + (b.1 - a.1) * k / steps;
            self.set(x, y, c);
        }
    }

    fn outline(&mut self, x0: usize, y0: usize, side: usize, c: [u8; 3]) {
        let (x0, y0, s) = (x0 as i64, y0 as i64, side as i64);
        self.line((x0 - 1, y0 - 1), (x0 + s, y0 - 1), c);
        self.line((x0 - 1, y0 + s), (x0 + s, y0 + s), c);
        self.line((x0 - 1, y0 - 1), (x0 - 1, y0 + s), c);
        self.line((x0 + s, y0 - 1), (x0 + s, y0 + s), c);
    }

    fn png(&self) -> anyhow::Result<Vec<u8>> {
        let mut bytes = Vec::new();
        let mut encoder = png::Encoder::new(&mut bytes, self.width as u32, self.height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().context("PNG header")?;
        writer.write_image_data(&self.rgb).context("PNG data")?;
        writer.finish().context("PNG end")?;
        Ok(bytes)
    }
}

/// A black-red-yellow-white ramp.
fn heat(v: f32) -> [u8; 3] {
    let v = v.clamp(0.0, 1.0);
    let r = (3.0 * v).min(1.0);
    let g = (3.0 * v - 1.0).clamp(0.0, 1.0);
    let b = (3.0 * v - 2.0).clamp(0.0, 1.0);
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// Panel geometry: `scale` pixels per cell, forward (increasing row) drawn upwards.
struct Panel {
    grid: Grid,
    scale: usize,
}

impl Panel {
    fn side(&self) -> usize {
        self.grid.size * self.scale
    }

    /// Pixel of a local position, relative to the panel corner.
    fn pixel(&self, q: [f64; 2]) -> (i64, i64) {
        let n = self.grid.size as f64;
        let s = self.scale as f64;
        let x = (n - self.grid.col_f(q[1])) * s;
        let y = (n - self.grid.row_f(q[0])) * s;
        (x.floor() as i64, y.floor() as i64)
    }

    fn map(&self, img: &mut Image, x0: usize, y0: usize, map: ArrayView2<f32>) {
        let (lo, hi) = map
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        let range = if hi > lo { hi - lo } else { 1.0 };
        let n = self.grid.size;
        for ((h, w), &v) in map.indexed_iter() {
            let c = heat((v - lo) / range);
            let (px, py) = ((n - 1 - w) * self.scale, (n - 1 - h) * self.scale);
            for dy in 0..self.scale {
                for dx in 0..self.scale {
                    img.set((x0 + px + dx) as i64, (y0 + py + dy) as i64, c);
                }
            }
        }
        img.outline(x0, y0, self.side(), GREY);
    }

    fn track(
        &self,
        img: &mut Image,
        x0: usize,
        y0: usize,
        points: &[[f64; 2]],
        c: [u8; 3],
        r: i64,
    ) {
        let px: Vec<(i64, i64)> = points
            .iter()
            .map(|&q| {
                let (x, y) = self.pixel(q);
                (x + x0 as i64, y + y0 as i64)
            })
            .collect();
        for w in px.windows(2) {
            img.line(w[0], w[1], c);
        }
        for &(x, y) in &px {
            img.dot(x, y, r, c);
        }
    }
}

/// Draws one target's PNG.
pub fn render_target(t: &RenderTarget) -> anyhow::Result<Vec<u8>> {
    let grid = Grid::new(t.config);
    let panel = Panel {
        grid,
        scale: (192 / grid.size).max(1),
    };
    let side = panel.side();
    let t_future = t.config.t_future();
    let steps: Vec<usize> = (1..t_future).step_by(2).collect();
    let filtered = match (&t.outputs.gdas, &t.outputs.mask) {
        (Some(d), Some(m)) => {
            let d = d.slice(s![t.index, .., .., ..]);
            let m = m.slice(s![t.index, .., .., ..]);
            Some(&d * &m)
        }
        _ => None,
    };
    let truth_maps = match t.truth {
        Some(truth) => Some(
            build_ground_truth(t.config, std::slice::from_ref(t.frame), &[truth.to_vec()])?.ogm,
        ),
        None => None,
    };
    let rows = 2 + usize::from(filtered.is_some()) + usize::from(truth_maps.is_some());
    let cols = steps.len().max(1);
    let mut img = Image::new(GAP + cols * (side + GAP), GAP + rows * (side + GAP));
    let origin = |row: usize, col: usize| (GAP + col * (side + GAP), GAP + row * (side + GAP));

    // Row 1: the scene.
    let (x0, y0) = origin(0, 0);
    img.outline(x0, y0, side, [0, 0, 0]);
    let full = img.clip;
    img.clip = (x0 as i64, y0 as i64, (x0 + side) as i64, (y0 + side) as i64);
    for (j, agent) in t.agents.iter().enumerate() {
        if j != t.index {
            let local: Vec<[f64; 2]> = agent
                .positions
                .iter()
                .map(|&p| t.frame.to_local(p))
                .collect();
            panel.track(&mut img, x0, y0, &local, GREY, 1);
        }
    }
    let observed: Vec<[f64; 2]> = t.agents[t.index]
        .positions
        .iter()
        .map(|&p| t.frame.to_local(p))
        .collect();
    let local_pred: Vec<[f64; 2]> = t.predicted.iter().map(|&p| t.frame.to_local(p)).collect();
    if let Some(truth) = t.truth {
        let mut local: Vec<[f64; 2]> = vec![*observed.last().expect("t_obs > 0")];
        local.extend(truth.iter().map(|&p| t.frame.to_local(p)));
        panel.track(&mut img, x0, y0, &local, GREEN, 1);
    }
    let mut pred_line = vec![*observed.last().expect("t_obs > 0")];
    pred_line.extend(&local_pred);
    panel.track(&mut img, x0, y0, &pred_line, RED, 1);
    panel.track(&mut img, x0, y0, &observed, BLUE, 2);
    img.clip = full;

    // Rows 2-4: maps at every other step, with the decoded position.
    let mut row = 1;
    let maps_row = |img: &mut Image, row: usize, maps: ndarray::ArrayView3<f32>, mark: bool| {
        for (col, &step) in steps.iter().enumerate() {
            let (x0, y0) = origin(row, col);
            panel.map(img, x0, y0, maps.slice(s![step, .., ..]));
            if mark {
                let (x, y) = panel.pixel(local_pred[step]);
                img.dot(x + x0 as i64, y + y0 as i64, 1, [40, 200, 255]);
            }
        }
    };
    maps_row(
        &mut img,
        row,
        t.outputs.ogm.slice(s![t.index, .., .., ..]),
        true,
    );
    row += 1;
    if let Some(f) = &filtered {
        maps_row(&mut img, row, f.view(), false);
        row += 1;
    }
    if let Some(gt) = &truth_maps {
        maps_row(&mut img, row, gt.slice(s![0, .., .., ..]), false);
    }
    img.png()
}
