//! `visionnet predict`: the next positions of every agent of a tracks file.

use std::fmt::Write as _;

use anyhow::{anyhow, Context};
use visionnet_core::cv_blend::constant_velocity_decoding;
use visionnet_core::data::{
    most_common_step, observation, read_frames_path, resample, AgentHistory, AgentId, Clock,
    FrameSpan, Observation, Resampled, Tracks,
};
use visionnet_core::decode::{decode_world, probability_maps};
use visionnet_core::modes::{certain, modes_after, Mode};
use visionnet_core::scene::build_inputs;
use visionnet_core::separation::Clearance;

use crate::common::{
    check_output_path, clearance_of, load_model, print_stdout, write_atomic, Failure, InputContext,
};
use crate::render::{render_target, RenderTarget};
use crate::{Format, PredictArgs};
use visionnet_core::predictor::Prediction;
use visionnet_core::views::ViewAverage;

pub fn run(args: &PredictArgs) -> Result<(), Failure> {
    if let Some(path) = &args.out {
        check_output_path(path)?;
    }
    if let Some(path) = &args.maps {
        check_output_path(path).map_err(|f| Failure::input(anyhow!("--maps: {}", f.error)))?;
    }
    if let Some(k) = args.modes {
        crate::eval::check_modes(k, args.mirror, args.turn_standing)?;
    }
    if let Some(dir) = args.render.as_ref().filter(|d| d.exists() && !d.is_dir()) {
        return Err(Failure::input(anyhow!(
            "--render {}: not a folder",
            dir.display()
        )));
    }
    if let Some(fps) = args.fps {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(Failure::input(anyhow!(
                "--fps {fps}: must be a positive number of frames per second"
            )));
        }
    }
    let model = load_model(args.weights.as_deref())?;
    let config = model.config().clone();
    // The file's own clearance unless the flag says otherwise.
    let clearance = clearance_of(args.clearance, Clearance::of_config(&config), config.dt)?;
    if let Some(k) = args.modes.filter(|&k| k > config.grid * config.grid) {
        return Err(Failure::input(anyhow!(
            "--modes {k}: more than the {} cells of the model's {} x {} maps",
            config.grid * config.grid,
            config.grid,
            config.grid
        )));
    }
    let pool = visionnet_core::threads::build_pool(args.threads).bad_input()?;
    // With neither view asked for, `average` returns the direct prediction as it is.
    let views = ViewAverage::new(&model, args.mirror, args.turn_standing, config.dt)
        .map_err(|_| crate::eval::turn_standing_error(args.turn_standing))?;
    let t_future = config.t_future();
    // Streamed: only the observed frames (and, for --render's ground truth, the frames after
    // them) are kept, so memory does not grow with the file. A file to resample is kept
    // whole (read_frames keeps a file with timestamps whole by itself).
    let span = if args.fps.is_some() {
        FrameSpan::ALL
    } else {
        FrameSpan {
            before: config.t_obs,
            after: if args.render.is_some() && args.at.is_some() {
                t_future
            } else {
                0
            },
            at: args.at,
        }
    };
    let (read, _) = read_frames_path(&args.tracks, span).bad_input()?;
    let timestamps = read.points.first().is_some_and(|p| p.timestamp.is_some());
    let clock = match (args.fps, timestamps) {
        (Some(fps), ts) => {
            if ts {
                eprintln!("visionnet: note: --fps {fps} given: the timestamp column is not used");
            }
            Some(Clock::Fps(fps))
        }
        (None, true) => Some(Clock::Timestamps),
        (None, false) => None,
    };
    let resampled = match clock {
        Some(clock) => {
            let r = resample(&read, clock, config.dt, args.at).bad_input()?;
            eprintln!("visionnet: note: {}", r.describe());
            Some(r)
        }
        None => None,
    };
    // The rows predicted from: the resampled ones where the input was resampled.
    let tracks: &Tracks = resampled.as_ref().map_or(&read, |r| &r.tracks);
    let at = resampled.as_ref().map_or(args.at, |r| Some(r.anchor));
    let obs = observation(tracks, config.t_obs, at, config.width).bad_input()?;
    let clock = Timeline::new(&obs, resampled.as_ref(), t_future, config.dt);
    if resampled.is_none() && obs.frames.windows(2).any(|w| w[1] - w[0] != clock.int_step) {
        let ids: Vec<String> = obs.frames.iter().map(|f| f.to_string()).collect();
        eprintln!(
            "visionnet: note: observed frame ids {} are unevenly spaced; they are taken as \
             consecutive steps of {} s, and predicted ids continue with the most common step {} \
             (--fps resamples by frame rate instead)",
            ids.join(", "),
            config.dt,
            clock.int_step
        );
    }
    if !obs.skipped.is_empty() {
        let ids: Vec<String> = obs.skipped.iter().map(|id| id.to_string()).collect();
        eprintln!(
            "visionnet: note: skipped agent(s) {} (not seen in all {} observed frames {}..={})",
            ids.join(", "),
            config.t_obs,
            clock.observed[0].text(),
            clock.observed[config.t_obs - 1].text()
        );
    }
    let (scene, outputs, positions, modes) = pool
        .install(|| -> visionnet_core::Result<_> {
            let scene = build_inputs(&config, &obs.agents)?;
            let outputs = model.forward(&scene.inputs)?;
            let mut direct = decode_world(&config, outputs.logits.view(), &scene.frames)?;
            let targets: Vec<&AgentHistory> = obs.agents.iter().collect();
            constant_velocity_decoding(&config, &targets, &mut direct)?;
            let mut positions = views
                .average(&obs.agents, Prediction::positions(direct), t_future)?
                .positions;
            // The whole scene's final prediction kept apart, after any view average.
            if let Some(c) = clearance {
                c.apply(&obs.agents, &mut positions);
            }
            let modes = match args.modes {
                // One pass (check_modes refused the views for K > 1): mode 1 is `positions`.
                Some(k) if k > 1 => Some(modes_after(
                    &config,
                    outputs.logits.view(),
                    &scene.frames,
                    &positions,
                    k,
                )?),
                _ => None,
            };
            // K = 1 (with or without the views): the one prediction, with all the mass.
            let modes = modes.or_else(|| args.modes.map(|_| certain(&positions)));
            Ok((scene, outputs, positions, modes))
        })
        .map_err(|e| Failure::from(anyhow::Error::new(e).context("prediction failed")))?;

    let text = match (args.format, &modes) {
        (Format::Csv, None) => csv(&obs, &clock, &positions),
        (Format::Csv, Some(modes)) => csv_modes(&obs, &clock, modes),
        (Format::Json, _) => json(
            tracks,
            &obs,
            &clock,
            resampled.as_ref(),
            &positions,
            modes.as_deref(),
        )?,
    };
    let maps = match &args.maps {
        Some(_) => {
            let ids: Vec<&AgentId> = obs.agents.iter().map(|a| &a.id).collect();
            let frames: Vec<serde_json::Value> =
                clock.future.iter().map(ClockFrame::json).collect();
            Some(crate::maps::maps_file(
                &config,
                probability_maps(outputs.logits.view()).view(),
                &scene.frames,
                &ids,
                &frames,
            )?)
        }
        None => None,
    };
    // Images first, output last: a run that fails leaves --out as it was.
    if let Some(dir) = &args.render {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))
            .bad_input()?;
        let end = obs.start + config.t_obs;
        let mut names = std::collections::HashSet::new();
        for (i, agent) in obs.agents.iter().enumerate() {
            let truth = ground_truth(tracks, &agent.id, end, &clock.future_ids());
            let target = RenderTarget {
                config: &config,
                index: i,
                agents: &obs.agents,
                frame: &scene.frames[i],
                predicted: &positions[i],
                truth: truth.as_deref(),
                outputs: &outputs,
            };
            let png = render_target(&target)?;
            // Distinct ids can share a safe stem (`a/b`, `a_b`): number the later ones.
            let stem = agent.id.file_stem();
            let mut name = format!("agent_{stem}.png");
            let mut k = 2;
            while !names.insert(name.clone()) {
                name = format!("agent_{stem}~{k}.png");
                k += 1;
            }
            write_atomic(&dir.join(name), &png)?;
        }
        eprintln!(
            "visionnet: note: wrote {} image(s) to {}",
            obs.agents.len(),
            dir.display()
        );
    }
    if let (Some(path), Some(bytes)) = (&args.maps, &maps) {
        write_atomic(path, bytes).map_err(|f| Failure {
            error: f.error.context("--maps"),
            code: f.code,
        })?;
    }
    match &args.out {
        Some(path) => write_atomic(path, text.as_bytes())?,
        None => print_stdout(&text)?,
    }

    Ok(())
}

/// A frame on the input's clock: its id (which falls between two frames when the input was
/// resampled at a rate that is not a whole number of frames) and, for an input with
/// timestamps, its time in seconds.
#[derive(Debug, Clone, Copy)]
struct ClockFrame {
    frame: f64,
    timestamp: Option<f64>,
}

impl ClockFrame {
    /// Whether the id is a whole frame, to the thousandth of a frame it is written to (a
    /// frame id fitted to timestamps is off by the timestamps' rounding).
    fn whole(&self) -> bool {
        (self.frame - self.frame.round()).abs() < 5e-4
    }

    /// The id as text: an integer when whole, else to a thousandth of a frame.
    fn text(&self) -> String {
        if self.whole() {
            format!("{}", self.frame.round() as i64)
        } else {
            let s = format!("{:.3}", self.frame);
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        }
    }

    /// The id as JSON: an integer when whole.
    fn json(&self) -> serde_json::Value {
        if self.whole() {
            serde_json::json!(self.frame.round() as i64)
        } else {
            serde_json::json!((self.frame * 1000.0).round() / 1000.0)
        }
    }
}

/// The observed and predicted frames on the input's clock.
struct Timeline {
    observed: Vec<ClockFrame>,
    future: Vec<ClockFrame>,
    /// The most common step of the observed frame ids (without resampling), for messages.
    int_step: i64,
    /// Input frames a model step spans.
    step: f64,
}

impl Timeline {
    fn new(obs: &Observation, resampled: Option<&Resampled>, t_future: usize, dt: f64) -> Self {
        let int_step = most_common_step(&obs.frames);
        match resampled {
            None => {
                let at = |frame: i64| ClockFrame {
                    frame: frame as f64,
                    timestamp: None,
                };
                let last = *obs.frames.last().expect("t_obs >= 2 frames");
                Self {
                    observed: obs.frames.iter().map(|&f| at(f)).collect(),
                    future: (1..=t_future as i64)
                        .map(|k| at(last + k * int_step))
                        .collect(),
                    int_step,
                    step: int_step as f64,
                }
            }
            Some(r) => {
                let stamped = matches!(r.clock, Clock::Timestamps);
                let at = |(frame, time): (f64, f64)| ClockFrame {
                    frame,
                    timestamp: stamped.then_some(time),
                };
                Self {
                    observed: obs
                        .frames
                        .iter()
                        .map(|&f| at(r.clock_of(f).expect("observed frames are samples")))
                        .collect(),
                    future: r.following(t_future).into_iter().map(at).collect(),
                    int_step,
                    step: r.frame_at(dt) - r.frame_at(0.0),
                }
            }
        }
    }

    /// The future frames' ids rounded to whole frames (the ids of resampled rows).
    fn future_ids(&self) -> Vec<i64> {
        self.future.iter().map(|f| f.frame.round() as i64).collect()
    }

    fn stamped(&self) -> bool {
        self.future.first().is_some_and(|f| f.timestamp.is_some())
    }
}

/// The agent's positions in the frames that follow the observation, when the file has them
/// all with the expected ids.
fn ground_truth(
    tracks: &Tracks,
    agent: &AgentId,
    end: usize,
    frames: &[i64],
) -> Option<Vec<[f64; 2]>> {
    let range = end..end + frames.len();
    if range.end > tracks.frames.len() || tracks.frames[range.clone()] != *frames {
        return None;
    }
    tracks.positions(agent, range)
}

fn csv(obs: &Observation, clock: &Timeline, positions: &[Vec<[f64; 2]>]) -> String {
    csv_table(obs, clock, "x,y", positions.len(), |a, k| {
        let p = positions[a][k];
        vec![format!("{:.4},{:.4}", p[0], p[1])]
    })
}

/// CSV of the modes: per step, agents in id order, each agent's modes in order.
fn csv_modes(obs: &Observation, clock: &Timeline, modes: &[Vec<Mode>]) -> String {
    csv_table(obs, clock, "mode,probability,x,y", modes.len(), |a, k| {
        modes[a]
            .iter()
            .enumerate()
            .map(|(m, mode)| {
                let p = mode.positions[k];
                format!("{},{:.6},{:.4},{:.4}", m + 1, mode.probability, p[0], p[1])
            })
            .collect()
    })
}

/// The CSV layout of both: step by step, the first `agents` agents in id order within a step,
/// `rows(agent, step)` giving that agent's rows (the `columns` between `agent_id` and the
/// timestamp, which comes last where the tracks have one).
fn csv_table(
    obs: &Observation,
    clock: &Timeline,
    columns: &str,
    agents: usize,
    rows: impl Fn(usize, usize) -> Vec<String>,
) -> String {
    let stamp = if clock.stamped() { ",timestamp" } else { "" };
    let mut text = format!("frame,agent_id,{columns}{stamp}\n");
    for (k, frame) in clock.future.iter().enumerate() {
        for (a, agent) in obs.agents.iter().take(agents).enumerate() {
            for row in rows(a, k) {
                let _ = write!(text, "{},{},{row}", frame.text(), agent.id);
                if let Some(t) = frame.timestamp {
                    let _ = write!(text, ",{t:.6}");
                }
                text.push('\n');
            }
        }
    }
    text
}

fn json(
    tracks: &Tracks,
    obs: &Observation,
    clock: &Timeline,
    resampled: Option<&Resampled>,
    positions: &[Vec<[f64; 2]>],
    modes: Option<&[Vec<Mode>]>,
) -> Result<String, Failure> {
    let agents: Vec<serde_json::Value> = obs
        .agents
        .iter()
        .zip(positions)
        .enumerate()
        .map(|(i, (agent, track))| {
            let mut v = serde_json::json!({
                "agent_id": agent.id,
                "observed": agent.positions,
                "predicted": track,
            });
            if let Some(modes) = modes {
                v["modes"] = modes[i]
                    .iter()
                    .map(|m| {
                        serde_json::json!({
                            "probability": m.probability,
                            "predicted": m.positions,
                        })
                    })
                    .collect();
            }
            v
        })
        .collect();
    let frames = |f: &[ClockFrame]| f.iter().map(ClockFrame::json).collect::<Vec<_>>();
    let mut value = serde_json::json!({
        "source": tracks.name,
        "frame_step": ClockFrame { frame: clock.step, timestamp: None }.json(),
        "observed_frames": frames(&clock.observed),
        "predicted_frames": frames(&clock.future),
        "skipped": obs.skipped,
        "agents": agents,
    });
    if clock.stamped() {
        let times: Vec<f64> = clock.future.iter().filter_map(|f| f.timestamp).collect();
        value["predicted_timestamps"] = serde_json::json!(times);
    }
    if let Some(r) = resampled {
        value["resampling"] = serde_json::json!(r.describe());
    }
    let mut text = serde_json::to_string_pretty(&value).map_err(anyhow::Error::from)?;
    text.push('\n');
    Ok(text)
}
