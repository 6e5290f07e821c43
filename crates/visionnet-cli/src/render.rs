//! `predict --render`: one PNG per target, drawn with plotters in the target's frame (origin
//! at its last observed position, forward = its heading = up, its left = left).
//!
//! Layout, top to bottom:
//! 1. the scene, in metres: the grid's extent, other agents' observed tracks (grey), the
//!    target's observed track (blue), its heading, its prediction (red) and, when the file holds
//!    the future frames, its ground truth (green); at its right the legend and how to read it;
//! 2. one row per kind of map, at every other future step (2, 4, ..., T), on one colour scale
//!    per row (its bar at the row's right): the predicted OGMs `σ(logits)` with the predicted
//!    position, the filtered GDAS `M_c · D` (when the model has an interaction network) and the
//!    ground-truth OGMs (when the future frames are known).
//!
//! Text is drawn with a font built into the binary (DejaVu Sans, `assets/`), so rendering needs
//! no system font.

use std::sync::OnceLock;

use anyhow::{anyhow, Context};
use ndarray::{s, Array2, ArrayView2, ArrayView3, Axis};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use visionnet_core::config::FutureFrame;
use visionnet_core::data::AgentHistory;
use visionnet_core::frame::{Grid, TargetFrame};
use visionnet_core::model::Outputs;
use visionnet_core::scene::build_ground_truth;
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

/// DejaVu Sans (licence: `assets/LICENSE-DejaVu.txt`), registered as plotters' sans-serif.
static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

fn register_font() -> anyhow::Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT_BYTES).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(anyhow!("the built-in font cannot be read"))
    }
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type Plot<'a> = DrawingArea<BitMapBackend<'a>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

// Page geometry, pixels.
const MARGIN: i32 = 24;
const TITLE_H: i32 = 44;
const SCENE_PLOT: i32 = 660;
const SCENE_Y_LABELS: i32 = 80;
const SCENE_X_LABELS: i32 = 64;
const SCENE_PAD_TOP: i32 = 10;
const SCENE_PAD_RIGHT: i32 = 18;
const SCENE_W: i32 = SCENE_Y_LABELS + SCENE_PLOT + SCENE_PAD_RIGHT;
const SCENE_H: i32 = SCENE_PAD_TOP + SCENE_PLOT + SCENE_X_LABELS;
const SIDE_GAP: i32 = 30;
const SIDE_MIN_W: i32 = 560;
const SCENE_ROW_GAP: i32 = 18;
const PANEL_GAP: i32 = 14;
const PANEL_TARGET: i32 = 210;
const MAX_WIDTH: i32 = 1600;
const BAR_GAP: i32 = 20;
const BAR_W: i32 = 22;
const BAR_BLOCK: i32 = BAR_GAP + BAR_W + 88;
const ROW_TITLE_H: i32 = 34;
const PANEL_TITLE_H: i32 = 26;
const ROW_GAP: i32 = 20;

/// What centres plotters' text (drawn a little high by its ab_glyph backend) on its anchor.
const TEXT_DROP: i32 = 2;

const TEXT: RGBColor = RGBColor(20, 20, 20);
const MUTED: RGBColor = RGBColor(70, 70, 70);
const OBSERVED: RGBColor = RGBColor(31, 90, 200);
const PREDICTED: RGBColor = RGBColor(215, 38, 38);
const TRUTH: RGBColor = RGBColor(20, 150, 60);
const OTHERS: RGBColor = RGBColor(150, 150, 150);
const GRID_LINE: RGBColor = RGBColor(120, 120, 120);
const HEADING: RGBColor = RGBColor(0, 0, 0);

fn text(size: f64) -> TextStyle<'static> {
    (FontFamily::SansSerif, size).into_font().color(&TEXT)
}

fn at(style: TextStyle<'static>, h: HPos, v: VPos) -> TextStyle<'static> {
    style.pos(Pos::new(h, v))
}

/// The page's parts that depend on the config: how many map columns and rows, their size.
struct Layout {
    width: i32,
    height: i32,
    cols: usize,
    panel: i32,
}

impl Layout {
    fn new(grid_size: usize, cols: usize, rows: usize) -> Self {
        let n = cols.max(1) as i32;
        let fit = (MAX_WIDTH - 2 * MARGIN - BAR_BLOCK - (n - 1) * PANEL_GAP) / n;
        let target = PANEL_TARGET.min(fit).max(48);
        // A whole number of pixels per cell where the cells are big enough to tell apart.
        let g = grid_size.max(1) as i32;
        let panel = if 2 * g <= target {
            target / g * g
        } else {
            target
        };
        let maps_w = 2 * MARGIN + n * panel + (n - 1) * PANEL_GAP + BAR_BLOCK;
        let scene_w = 2 * MARGIN + SCENE_W + SIDE_GAP + SIDE_MIN_W;
        let width = maps_w.max(scene_w);
        let height = MARGIN
            + TITLE_H
            + SCENE_H
            + rows as i32 * (SCENE_ROW_GAP + ROW_TITLE_H + PANEL_TITLE_H + panel)
            + (rows as i32 - 1).max(0) * (ROW_GAP - SCENE_ROW_GAP)
            + MARGIN;
        Self {
            width,
            height,
            cols,
            panel,
        }
    }

    /// Top of map row `r` (its title).
    fn row_top(&self, r: usize) -> i32 {
        MARGIN
            + TITLE_H
            + SCENE_H
            + SCENE_ROW_GAP
            + r as i32 * (ROW_TITLE_H + PANEL_TITLE_H + self.panel + ROW_GAP)
    }

    fn panel_left(&self, c: usize) -> i32 {
        MARGIN + c as i32 * (self.panel + PANEL_GAP)
    }
}

/// The drawing's coordinates: `(u, v)` = (metres to the target's right, metres forward). Local
/// `y` is the target's left, so `u = -y` puts its left on the left of the page.
fn uv(q: [f64; 2]) -> (f64, f64) {
    (-q[1], q[0])
}

/// A box in drawing coordinates.
#[derive(Clone, Copy)]
struct Bounds {
    u: (f64, f64),
    v: (f64, f64),
}

impl Bounds {
    fn of_grid(g: &Grid) -> Self {
        let e = g.cell * g.size as f64;
        Self {
            u: (-(g.y_min + e), -g.y_min),
            v: (g.x_min, g.x_min + e),
        }
    }

    fn grown(self, m: f64) -> Self {
        Self {
            u: (self.u.0 - m, self.u.1 + m),
            v: (self.v.0 - m, self.v.1 + m),
        }
    }

    fn contains(&self, p: (f64, f64)) -> bool {
        (self.u.0..=self.u.1).contains(&p.0) && (self.v.0..=self.v.1).contains(&p.1)
    }

    /// The part of segment `a`-`b` inside the box (Liang-Barsky), if any.
    fn clip(&self, a: (f64, f64), b: (f64, f64)) -> Option<((f64, f64), (f64, f64))> {
        let (du, dv) = (b.0 - a.0, b.1 - a.1);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (p, q) in [
            (-du, a.0 - self.u.0),
            (du, self.u.1 - a.0),
            (-dv, a.1 - self.v.0),
            (dv, self.v.1 - a.1),
        ] {
            if p == 0.0 {
                if q < 0.0 {
                    return None;
                }
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
            }
        }
        (t0 <= t1).then_some((
            (a.0 + t0 * du, a.1 + t0 * dv),
            (a.0 + t1 * du, a.1 + t1 * dv),
        ))
    }
}

/// A number as a short label: no trailing zeros, no `-0`.
fn short(v: f64, decimals: usize) -> String {
    let mut s = format!("{v:.decimals$}");
    if s.contains('.') {
        s = s.trim_end_matches('0').trim_end_matches('.').to_string();
    }
    if s == "-0" {
        s = "0".into();
    }
    s
}

/// A colour-scale value, with as many decimals as the range needs.
fn scale_label(v: f32, span: f32) -> String {
    let decimals = if span >= 10.0 {
        1
    } else if span >= 1.0 {
        2
    } else {
        3
    };
    short(v as f64, decimals)
}

/// Splits `text` into lines no wider than `width` pixels.
fn wrap(area: &Area, text: &str, style: &TextStyle, width: i32) -> anyhow::Result<Vec<String>> {
    let mut lines = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        let candidate = if line.is_empty() {
            word.to_string()
        } else {
            format!("{line} {word}")
        };
        let (w, _) = area.estimate_text_size(&candidate, style)?;
        if w as i32 > width && !line.is_empty() {
            lines.push(std::mem::replace(&mut line, word.to_string()));
        } else {
            line = candidate;
        }
    }
    if !line.is_empty() {
        lines.push(line);
    }
    Ok(lines)
}

/// One row of maps: its title and the maps of the steps shown.
struct MapRow {
    title: String,
    maps: Vec<Array2<f32>>,
    /// Mark the predicted position on each panel.
    mark_prediction: bool,
    /// The maps are those of `Decode_p` and its ground truth: each step's in its own map frame
    /// on the predicted maps' grid (`future_frame`, `future_anchor`), not the target frame.
    predicted_frame: bool,
}

/// Draws one target's PNG.
pub fn render_target(t: &RenderTarget) -> anyhow::Result<Vec<u8>> {
    register_font()?;
    let config = t.config;
    let grid = Grid::new(config);
    let t_future = config.t_future();
    // Step k (1-based) is map index k - 1: every other step, 2, 4, ..., T.
    let steps: Vec<usize> = (1..t_future).step_by(2).collect();
    let rows = map_rows(t, &steps)?;
    let layout = Layout::new(grid.size, steps.len(), rows.len());

    let (w, h) = (layout.width as u32, layout.height as u32);
    let mut rgb = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        draw_page(&root, t, &grid, &layout, &steps, &rows)?;
        root.present()?;
    }
    encode_png(w, h, &rgb)
}

fn map_rows(t: &RenderTarget, steps: &[usize]) -> anyhow::Result<Vec<MapRow>> {
    let pick = |maps: ArrayView3<f32>| -> Vec<Array2<f32>> {
        steps
            .iter()
            .map(|&k| maps.index_axis(Axis(0), k).to_owned())
            .collect()
    };
    let mut rows = vec![MapRow {
        title: format!("predicted OGM  σ(logits){}", moved_note(t.config)),
        maps: pick(t.outputs.ogm.slice(s![t.index, .., .., ..])),
        mark_prediction: true,
        predicted_frame: true,
    }];
    if let (Some(d), Some(m)) = (&t.outputs.gdas, &t.outputs.mask) {
        let d = d.slice(s![t.index, .., .., ..]);
        let m = m.slice(s![t.index, .., .., ..]);
        let filtered = &d * &m;
        rows.push(MapRow {
            title: "filtered GDAS  M_c · D".into(),
            maps: pick(filtered.view()),
            mark_prediction: false,
            predicted_frame: false,
        });
    }
    if let Some(truth) = t.truth {
        let gt = build_ground_truth(t.config, std::slice::from_ref(t.frame), &[truth.to_vec()])
            .context("ground-truth maps")?;
        rows.push(MapRow {
            title: format!("ground-truth OGM{}", moved_note(t.config)),
            maps: pick(gt.ogm.slice(s![0, .., .., ..])),
            mark_prediction: false,
            predicted_frame: true,
        });
    }
    Ok(rows)
}

/// What a row of predicted maps is relative to, where not the target frame.
fn moved_note(config: &Config) -> &'static str {
    match config.future_frame {
        FutureFrame::Target => "",
        FutureFrame::ConstantVelocity => ", relative to constant velocity (+: its position)",
    }
}

fn encode_png(w: u32, h: u32, rgb: &[u8]) -> anyhow::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().context("PNG header")?;
    writer.write_image_data(rgb).context("PNG data")?;
    writer.finish().context("PNG end")?;
    Ok(bytes)
}

fn draw_page(
    root: &Area,
    t: &RenderTarget,
    grid: &Grid,
    layout: &Layout,
    steps: &[usize],
    rows: &[MapRow],
) -> anyhow::Result<()> {
    let id = t.agents[t.index].id.to_string();
    let title = if t.truth.is_some() {
        format!("agent {id}: observed, predicted and ground truth, in the agent's own frame")
    } else {
        format!("agent {id}: observed and predicted, in the agent's own frame")
    };
    root.draw(&Text::new(
        title,
        (MARGIN, MARGIN + 8),
        at(text(26.0), HPos::Left, VPos::Top),
    ))?;
    let local_pred: Vec<[f64; 2]> = t.predicted.iter().map(|&p| t.frame.to_local(p)).collect();
    draw_scene(root, t, grid, &local_pred)?;
    draw_side(root, t, grid, layout, steps.last().map_or(0, |&k| k + 1))?;
    for (r, row) in rows.iter().enumerate() {
        draw_map_row(root, t, grid, layout, steps, r, row, &local_pred)?;
    }
    Ok(())
}

/// A track as line segments clipped to the view, with a marker at each point inside it.
fn draw_track(
    plot: &Plot,
    bounds: &Bounds,
    points: &[(f64, f64)],
    colour: RGBColor,
    width: u32,
    mark: Mark,
) -> anyhow::Result<()> {
    for w in points.windows(2) {
        if let Some((a, b)) = bounds.clip(w[0], w[1]) {
            plot.draw(&PathElement::new(vec![a, b], colour.stroke_width(width)))?;
        }
    }
    for &p in points.iter().filter(|&&p| bounds.contains(p)) {
        match mark {
            Mark::Dot(r) => plot.draw(&Circle::new(p, r, colour.filled()))?,
            Mark::Triangle(r) => plot.draw(&TriangleMarker::new(p, r, colour.filled()))?,
        }
    }
    Ok(())
}

fn draw_scene(
    root: &Area,
    t: &RenderTarget,
    grid: &Grid,
    local_pred: &[[f64; 2]],
) -> anyhow::Result<()> {
    let extent = grid.cell * grid.size as f64;
    let grid_box = Bounds::of_grid(grid);
    let view = grid_box.grown(0.0625 * extent);
    let area = root
        .clone()
        .shrink((MARGIN, MARGIN + TITLE_H), (SCENE_W, SCENE_H));
    let mut chart = ChartBuilder::on(&area)
        .margin_top(SCENE_PAD_TOP)
        .margin_right(SCENE_PAD_RIGHT)
        .x_label_area_size(SCENE_X_LABELS)
        .y_label_area_size(SCENE_Y_LABELS)
        .build_cartesian_2d(view.u.0..view.u.1, view.v.0..view.v.1)?;
    let lateral = |u: &f64| short(-*u, 1);
    let forward = |v: &f64| short(*v, 1);
    chart
        .configure_mesh()
        .x_labels(12)
        .y_labels(12)
        .x_label_formatter(&lateral)
        .y_label_formatter(&forward)
        .x_desc("lateral, m  (+ = the agent's left, drawn to the left)")
        .y_desc("forward (heading), m")
        .label_style(text(16.0))
        .axis_desc_style(text(18.0))
        .bold_line_style(RGBColor(222, 222, 222))
        .light_line_style(RGBColor(242, 242, 242))
        .axis_style(RGBColor(60, 60, 60))
        .draw()?;
    let plot = chart.plotting_area().clone();

    // The grid's extent, dashed.
    let corners = [
        (grid_box.u.0, grid_box.v.0),
        (grid_box.u.1, grid_box.v.0),
        (grid_box.u.1, grid_box.v.1),
        (grid_box.u.0, grid_box.v.1),
        (grid_box.u.0, grid_box.v.0),
    ];
    for w in corners.windows(2) {
        dashed(&plot, w[0], w[1], 0.25, GRID_LINE.stroke_width(2))?;
    }

    // The heading: an arrow from the origin along forward.
    let len = 0.1 * extent;
    let half = 0.022 * extent;
    plot.draw(&PathElement::new(
        vec![(0.0, 0.0), (0.0, 0.75 * len)],
        HEADING.stroke_width(3),
    ))?;
    plot.draw(&Polygon::new(
        vec![(-half, 0.7 * len), (half, 0.7 * len), (0.0, len)],
        HEADING.filled(),
    ))?;

    // Other agents: observed tracks and their ids at their last position.
    for (j, agent) in t.agents.iter().enumerate() {
        if j == t.index {
            continue;
        }
        let pts: Vec<(f64, f64)> = agent
            .positions
            .iter()
            .map(|&p| uv(t.frame.to_local(p)))
            .collect();
        draw_track(&plot, &view, &pts, OTHERS, 2, Mark::Dot(2))?;
        if let Some(&last) = pts.last().filter(|&&p| view.contains(p)) {
            plot.draw(&Circle::new(last, 4, OTHERS.filled()))?;
            plot.draw(
                &(EmptyElement::at(last)
                    + Text::new(
                        agent.id.to_string(),
                        (6, -6),
                        at(text(13.0).color(&MUTED), HPos::Left, VPos::Bottom),
                    )),
            )?;
        }
    }

    let observed: Vec<(f64, f64)> = t.agents[t.index]
        .positions
        .iter()
        .map(|&p| uv(t.frame.to_local(p)))
        .collect();
    let origin = *observed.last().expect("t_obs > 0");
    if let Some(truth) = t.truth {
        let mut pts = vec![origin];
        pts.extend(truth.iter().map(|&p| uv(t.frame.to_local(p))));
        draw_track(&plot, &view, &pts, TRUTH, 2, Mark::Triangle(5))?;
    }
    let mut pts = vec![origin];
    pts.extend(local_pred.iter().map(|&q| uv(q)));
    draw_track(&plot, &view, &pts, PREDICTED, 2, Mark::Dot(3))?;
    draw_track(&plot, &view, &observed, OBSERVED, 3, Mark::Dot(4))?;
    plot.draw(&Circle::new(origin, 8, OBSERVED.stroke_width(2)))?;
    Ok(())
}

/// A dashed straight line, `dash` metres on and off.
fn dashed(
    plot: &Plot,
    a: (f64, f64),
    b: (f64, f64),
    dash: f64,
    style: ShapeStyle,
) -> anyhow::Result<()> {
    let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
    let n = (len / dash).ceil().max(1.0) as usize;
    for k in (0..n).step_by(2) {
        let t0 = k as f64 / n as f64;
        let t1 = ((k + 1) as f64 / n as f64).min(1.0);
        let p = |t: f64| (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        plot.draw(&PathElement::new(vec![p(t0), p(t1)], style))?;
    }
    Ok(())
}

/// The legend and the notes at the scene's right.
fn draw_side(
    root: &Area,
    t: &RenderTarget,
    grid: &Grid,
    layout: &Layout,
    last_shown: usize,
) -> anyhow::Result<()> {
    let config = t.config;
    let x0 = MARGIN + SCENE_W + SIDE_GAP;
    let width = layout.width - MARGIN - x0;
    let mut y = MARGIN + TITLE_H + SCENE_PAD_TOP;
    let secs = |k: usize| short(k as f64 * config.dt, 2);
    let t_future = config.t_future();
    let extent = grid.cell * grid.size as f64;

    root.draw(&Text::new(
        "legend",
        (x0, y),
        at(text(20.0), HPos::Left, VPos::Top),
    ))?;
    y += 36;
    let entry_style = at(text(17.0), HPos::Left, VPos::Center);
    let mut entries: Vec<(Symbol, String)> = vec![
        (
            Symbol::Track(OBSERVED, 3, Mark::Dot(4)),
            format!(
                "observed track of the target ({} positions, {} s)",
                config.t_obs,
                secs(config.t_obs - 1)
            ),
        ),
        (
            Symbol::Ring(OBSERVED),
            "last observed position = origin (time t)".into(),
        ),
        (Symbol::Arrow, "heading at time t = forward (up)".into()),
        (
            Symbol::Track(PREDICTED, 2, Mark::Dot(3)),
            format!("predicted ({t_future} steps, to t + {} s)", secs(t_future)),
        ),
    ];
    if t.truth.is_some() {
        entries.push((
            Symbol::Track(TRUTH, 2, Mark::Triangle(5)),
            "ground truth (the file's later frames)".into(),
        ));
    }
    entries.push((
        Symbol::Track(OTHERS, 2, Mark::Dot(2)),
        "other agents, observed (id at the last position)".into(),
    ));
    entries.push((
        Symbol::Dashed,
        format!(
            "grid of the maps below: {} × {} cells of {} m",
            grid.size,
            grid.size,
            short(grid.cell, 3)
        ),
    ));
    for (symbol, label) in &entries {
        let cy = y + 14;
        symbol.draw(root, x0, cy)?;
        // plotters' glyphs sit a little above the anchor: + TEXT_DROP centres them.
        root.draw(&Text::new(
            label.as_str(),
            (x0 + 56, cy + TEXT_DROP),
            entry_style.clone(),
        ))?;
        y += 33;
    }

    y += 26;
    root.draw(&Text::new(
        "how to read it",
        (x0, y),
        at(text(20.0), HPos::Left, VPos::Top),
    ))?;
    y += 38;
    let heading_deg = {
        let d = t.frame.heading.to_degrees().rem_euclid(360.0);
        if d > 180.0 {
            d - 360.0
        } else {
            d
        }
    };
    let o = t.frame.origin;
    let mut notes = vec![
        format!(
            "Positions are in metres in agent {}'s frame: the origin is its last observed \
             position (world x = {}, y = {}), forward is its heading there ({}° from the world's \
             x axis).",
            t.agents[t.index].id,
            short(o[0], 2),
            short(o[1], 2),
            short(heading_deg, 1)
        ),
        format!(
            "One dot per step of {} s; t is the last observed frame.",
            short(config.dt, 3)
        ),
    ];
    if let Some(truth) = t.truth {
        let d: Vec<f64> = t
            .predicted
            .iter()
            .zip(truth)
            .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
            .collect();
        if let Some(&fde) = d.last() {
            let ade = d.iter().sum::<f64>() / d.len() as f64;
            notes.push(format!(
                "Prediction error: {} m on average over the {} steps, {} m at the last one.",
                short(ade, 2),
                d.len(),
                short(fde, 2)
            ));
        }
    } else {
        notes.push(
            "No ground truth: the file has no frames after the observed ones (--at FRAME \
             observes earlier frames)."
                .into(),
        );
    }
    notes.push(format!(
        "The maps below cover the dashed grid ({} m × {} m, drawn the same way: forward up, \
         left to the left) at steps 2, 4, …, {}; × marks the origin. Each row has one colour \
         scale (dark = low, yellow = high), its range on the bar at the row's right.",
        short(extent, 2),
        short(extent, 2),
        last_shown
    ));
    if t.config.future_frame == FutureFrame::ConstantVelocity {
        notes.push(
            "This model draws its predicted maps (and their ground truth) relative to constant \
             velocity: each step's map is moved on by the last observed step, so its × is where \
             constant velocity puts the agent, and a blob off it is the predicted deviation."
                .into(),
        );
    }
    let style = at(text(17.0).color(&MUTED), HPos::Left, VPos::Top);
    for note in &notes {
        for line in wrap(root, note, &style, width)? {
            root.draw(&Text::new(line, (x0, y), style.clone()))?;
            y += 25;
        }
        y += 12;
    }
    Ok(())
}

#[derive(Clone, Copy)]
enum Mark {
    Dot(i32),
    Triangle(i32),
}

/// A legend sample.
enum Symbol {
    Track(RGBColor, u32, Mark),
    Ring(RGBColor),
    Arrow,
    Dashed,
}

impl Symbol {
    fn draw(&self, root: &Area, x0: i32, cy: i32) -> anyhow::Result<()> {
        match self {
            Symbol::Track(c, width, mark) => {
                root.draw(&PathElement::new(
                    vec![(x0, cy), (x0 + 40, cy)],
                    c.stroke_width(*width),
                ))?;
                for x in [x0 + 6, x0 + 34] {
                    match mark {
                        Mark::Dot(r) => root.draw(&Circle::new((x, cy), *r, c.filled()))?,
                        Mark::Triangle(r) => {
                            root.draw(&TriangleMarker::new((x, cy), *r, c.filled()))?
                        }
                    }
                }
            }
            Symbol::Ring(c) => {
                root.draw(&Circle::new((x0 + 20, cy), 8, c.stroke_width(2)))?;
                root.draw(&Circle::new((x0 + 20, cy), 4, c.filled()))?;
            }
            Symbol::Arrow => {
                root.draw(&PathElement::new(
                    vec![(x0 + 20, cy + 11), (x0 + 20, cy - 3)],
                    HEADING.stroke_width(3),
                ))?;
                root.draw(&Polygon::new(
                    vec![(x0 + 14, cy - 2), (x0 + 26, cy - 2), (x0 + 20, cy - 12)],
                    HEADING.filled(),
                ))?;
            }
            Symbol::Dashed => {
                for k in 0..4 {
                    let x = x0 + k * 11;
                    root.draw(&PathElement::new(
                        vec![(x, cy), (x + 6, cy)],
                        GRID_LINE.stroke_width(2),
                    ))?;
                }
            }
        }
        Ok(())
    }
}

#[allow(clippy::too_many_arguments)]
fn draw_map_row(
    root: &Area,
    t: &RenderTarget,
    grid: &Grid,
    layout: &Layout,
    steps: &[usize],
    r: usize,
    row: &MapRow,
    local_pred: &[[f64; 2]],
) -> anyhow::Result<()> {
    let (lo, hi) = row
        .maps
        .iter()
        .flat_map(|m| m.iter())
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
    let hi_scale = if hi > lo { hi } else { lo + 1.0 };
    let span = hi_scale - lo;

    let top = layout.row_top(r);
    let mut title = format!(
        "{}: one colour scale for the row, {} to {}",
        row.title,
        scale_label(lo, span),
        scale_label(hi, span)
    );
    if row.mark_prediction {
        title.push_str("   (red ring: predicted position)");
    }
    root.draw(&Text::new(
        title,
        (MARGIN, top + 4),
        at(text(20.0), HPos::Left, VPos::Top),
    ))?;

    let panel_top = top + ROW_TITLE_H + PANEL_TITLE_H;
    let s = layout.panel;
    // Decode_p's maps lie on their own grid, step k's map moved on by k advances.
    let future_grid = Grid::future(t.config);
    let grid = if row.predicted_frame {
        &future_grid
    } else {
        grid
    };
    let cell_box = Bounds::of_grid(grid);
    for (c, (&k, map)) in steps.iter().zip(&row.maps).enumerate() {
        let left = layout.panel_left(c);
        let step = k + 1;
        root.draw(&Text::new(
            format!("step {step}: t + {} s", short(step as f64 * t.config.dt, 2)),
            (left + s / 2, top + ROW_TITLE_H + 2),
            at(text(16.0), HPos::Center, VPos::Top),
        ))?;
        let area = root.clone().shrink((left, panel_top), (s, s));
        let chart = ChartBuilder::on(&area)
            .build_cartesian_2d(cell_box.u.0..cell_box.u.1, cell_box.v.0..cell_box.v.1)?;
        let plot = chart.plotting_area();
        draw_cells(plot, grid, map.view(), lo, hi_scale)?;
        plot.draw(&Cross::new((0.0, 0.0), 4, WHITE.stroke_width(1)))?;
        if row.mark_prediction {
            if let (Some(&q), Some(&world)) = (local_pred.get(k), t.predicted.get(k)) {
                let q = if row.predicted_frame {
                    t.frame.future_to_local(k, world)
                } else {
                    q
                };
                let p = uv(q);
                if cell_box.contains(p) {
                    plot.draw(&Circle::new(p, 7, WHITE.stroke_width(3)))?;
                    plot.draw(&Circle::new(p, 7, PREDICTED.stroke_width(2)))?;
                }
            }
        }
        root.draw(&Rectangle::new(
            [(left - 1, panel_top - 1), (left + s, panel_top + s)],
            GRID_LINE.stroke_width(1),
        ))?;
    }
    draw_colour_bar(root, layout, panel_top, lo, hi_scale)?;
    Ok(())
}

/// Viridis (matplotlib's), sampled at nine evenly spaced points.
const VIRIDIS: [[f32; 3]; 9] = [
    [68.0, 1.0, 84.0],
    [72.0, 40.0, 120.0],
    [62.0, 73.0, 137.0],
    [49.0, 104.0, 142.0],
    [38.0, 130.0, 142.0],
    [31.0, 158.0, 137.0],
    [53.0, 183.0, 121.0],
    [110.0, 206.0, 88.0],
    [253.0, 231.0, 37.0],
];

/// The colour of `v` on the scale `lo..=hi` (viridis, linear).
fn colour(v: f32, lo: f32, hi: f32) -> RGBColor {
    let f = if v.is_finite() && hi > lo {
        ((v - lo) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = f * (VIRIDIS.len() - 1) as f32;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let r = x - i as f32;
    let mix = |c: usize| (VIRIDIS[i][c] + r * (VIRIDIS[i + 1][c] - VIRIDIS[i][c])).round() as u8;
    RGBColor(mix(0), mix(1), mix(2))
}

fn draw_cells(
    plot: &Plot,
    grid: &Grid,
    map: ArrayView2<f32>,
    lo: f32,
    hi: f32,
) -> anyhow::Result<()> {
    let (c, e) = (grid.cell, grid.cell * grid.size as f64);
    let (x_min, y_min) = (grid.x_min, grid.y_min);
    plot.draw(&Rectangle::new(
        [(-(y_min + e), x_min), (-y_min, x_min + e)],
        colour(lo, lo, hi).filled(),
    ))?;
    let floor = colour(lo, lo, hi);
    for ((h, w), &v) in map.indexed_iter() {
        let fill = colour(v, lo, hi);
        if fill == floor {
            continue;
        }
        let (h, w) = (h as f64, w as f64);
        plot.draw(&Rectangle::new(
            [
                (-(y_min + (w + 1.0) * c), x_min + h * c),
                (-(y_min + w * c), x_min + (h + 1.0) * c),
            ],
            fill.filled(),
        ))?;
    }
    Ok(())
}

/// The row's colour bar, with the values at five ticks (its ends are the row's range).
fn draw_colour_bar(root: &Area, layout: &Layout, top: i32, lo: f32, hi: f32) -> anyhow::Result<()> {
    let n = layout.cols.max(1) as i32;
    let x = MARGIN + n * layout.panel + (n - 1) * PANEL_GAP + BAR_GAP;
    let s = layout.panel;
    for i in 0..s {
        let f = 1.0 - i as f32 / (s - 1).max(1) as f32;
        let c = colour(lo + f * (hi - lo), lo, hi);
        root.draw(&Rectangle::new(
            [(x, top + i), (x + BAR_W, top + i + 1)],
            c.filled(),
        ))?;
    }
    root.draw(&Rectangle::new(
        [(x - 1, top - 1), (x + BAR_W, top + s)],
        GRID_LINE.stroke_width(1),
    ))?;
    let style = at(text(14.0), HPos::Left, VPos::Center);
    for i in 0..=4 {
        let f = i as f32 / 4.0;
        let y = top + ((1.0 - f) * (s - 1) as f32).round() as i32;
        root.draw(&PathElement::new(
            vec![(x + BAR_W, y), (x + BAR_W + 5, y)],
            GRID_LINE.stroke_width(1),
        ))?;
        root.draw(&Text::new(
            scale_label(lo + f * (hi - lo), hi - lo),
            (x + BAR_W + 8, y + TEXT_DROP),
            style.clone(),
        ))?;
    }
    root.draw(&Text::new(
        "value",
        (x + BAR_W / 2, top - PANEL_TITLE_H + 2),
        at(text(14.0), HPos::Center, VPos::Top),
    ))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array4;

    fn line(id: i64, start: [f64; 2], step: [f64; 2]) -> AgentHistory {
        AgentHistory {
            id: id.into(),
            positions: (0..8)
                .map(|k| [start[0] + step[0] * k as f64, start[1] + step[1] * k as f64])
                .collect(),
            width: 0.5,
        }
    }

    /// A Gaussian blob per step, moving forward.
    fn blobs(config: &Config, n: usize) -> Array4<f32> {
        let g = config.grid;
        let t = config.t_future();
        Array4::from_shape_fn((n, t, g, g), |(_, k, h, w)| {
            let (ch, cw) = (g as f32 * 0.25 + 2.0 * k as f32, g as f32 * 0.5);
            let d2 = (h as f32 - ch).powi(2) + (w as f32 - cw).powi(2);
            (-d2 / (8.0 + k as f32)).exp()
        })
    }

    fn decode(png_bytes: &[u8]) -> (u32, u32, Vec<u8>) {
        let decoder = png::Decoder::new(std::io::Cursor::new(png_bytes));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    fn render(with_maps: bool, with_truth: bool) -> (Vec<u8>, Layout, usize) {
        let config = Config::compact();
        let agents = vec![
            line(7, [0.0, 0.0], [0.4, 0.1]),
            line(8, [1.0, 2.0], [0.3, 0.0]),
            line(9, [50.0, 50.0], [0.0, 0.3]),
        ];
        let track = &agents[0].positions;
        let states = visionnet_core::kinematics::motion_states(track, config.dt);
        let heading = states.last().expect("a track of 8 positions").theta;
        let frame = visionnet_core::frame::TargetFrame::new(track[track.len() - 1], heading);
        let t_future = config.t_future();
        let predicted: Vec<[f64; 2]> = (1..=t_future)
            .map(|k| frame.to_world([0.4 * k as f64, 0.05 * k as f64]))
            .collect();
        let truth: Vec<[f64; 2]> = (1..=t_future)
            .map(|k| frame.to_world([0.42 * k as f64, -0.05 * k as f64]))
            .collect();
        let ogm = blobs(&config, agents.len());
        let outputs = Outputs {
            logits: ogm.mapv(|p| (p.max(1e-6) / (1.0 - p).max(1e-6)).ln()),
            ogm: ogm.clone(),
            gdas: with_maps.then(|| ogm.mapv(|v| 1.0 - v)),
            mask: with_maps.then(|| ogm.mapv(|_| 0.5)),
        };
        let target = RenderTarget {
            config: &config,
            index: 0,
            agents: &agents,
            frame: &frame,
            predicted: &predicted,
            truth: with_truth.then_some(&truth[..]),
            outputs: &outputs,
        };
        let bytes = render_target(&target).unwrap();
        let rows = 1 + usize::from(with_maps) + usize::from(with_truth);
        (bytes, Layout::new(config.grid, t_future / 2, rows), rows)
    }

    #[test]
    fn a_synthetic_target_renders_to_a_full_page() {
        for (maps, truth) in [(true, true), (false, false), (true, false)] {
            let (bytes, layout, rows) = render(maps, truth);
            let (w, h, rgb) = decode(&bytes);
            assert_eq!((w as i32, h as i32), (layout.width, layout.height));
            assert!((1400..=1600).contains(&w), "{w}");
            let pixels: Vec<&[u8]> = rgb.chunks(3).collect();
            let inked = pixels.iter().filter(|p| p != &&[255, 255, 255]).count();
            assert!(
                inked * 10 > pixels.len(),
                "{inked} of {} pixels",
                pixels.len()
            );
            let colours: std::collections::HashSet<&[u8]> = pixels.iter().copied().collect();
            assert!(colours.len() > 100, "{} colours", colours.len());
            // The title's text (drawn through the built-in font) is there.
            let title = &rgb[(MARGIN as usize * w as usize * 3)
                ..((MARGIN + TITLE_H) as usize * w as usize * 3)];
            assert!(title.chunks(3).filter(|p| p[0] < 100).count() > 500);
            // Every map row's panels are drawn: the first panel's centre is not white.
            for r in 0..rows {
                let y = layout.row_top(r) + ROW_TITLE_H + PANEL_TITLE_H + layout.panel / 2;
                let x = layout.panel_left(0) + layout.panel / 4;
                let i = (y as usize * w as usize + x as usize) * 3;
                assert_ne!(&rgb[i..i + 3], &[255, 255, 255], "row {r}");
            }
        }
    }

    #[test]
    fn segments_are_clipped_to_the_view() {
        let b = Bounds {
            u: (-1.0, 1.0),
            v: (0.0, 2.0),
        };
        assert!(b.clip((-3.0, 5.0), (3.0, 5.0)).is_none());
        let (a, c) = b.clip((-3.0, 1.0), (3.0, 1.0)).unwrap();
        assert_eq!((a, c), ((-1.0, 1.0), (1.0, 1.0)));
        let (a, c) = b.clip((0.0, 1.0), (0.5, 1.5)).unwrap();
        assert_eq!((a, c), ((0.0, 1.0), (0.5, 1.5)));
    }

    #[test]
    fn labels_are_short() {
        assert_eq!(short(-0.0001, 1), "0");
        assert_eq!(short(1.60, 2), "1.6");
        assert_eq!(short(8.0, 1), "8");
        assert_eq!(scale_label(0.8734, 0.9), "0.873");
    }
}
