//! `visionnet predict`: the next positions of every agent of a tracks file.

use std::fmt::Write as _;

use anyhow::{anyhow, Context};
use visionnet_core::data::{
    most_common_step, observation, read_frames_path, FrameSpan, Observation, Tracks,
};
use visionnet_core::decode::decode_world;
use visionnet_core::scene::build_inputs;

use crate::common::{load_model, write_atomic, Failure, InputContext};
use crate::render::{render_target, RenderTarget};
use crate::{Format, PredictArgs};
use visionnet_core::evaluate::Prediction;
use visionnet_core::views::ViewAverage;

pub fn run(args: &PredictArgs) -> Result<(), Failure> {
    let mut model = load_model(args.weights.as_deref())?;
    if let Some(dt) = args.dt {
        // The views below predict through the model, so it carries the run's dt.
        model.set_dt(dt).map_err(|_| {
            Failure::input(anyhow!("--dt {dt}: must be a positive number of seconds"))
        })?;
    }
    let config = model.config().clone();
    let pool = visionnet_core::threads::build_pool(args.threads).bad_input()?;
    // With neither view asked for, `average` returns the direct prediction as it is.
    let views = ViewAverage::new(&model, args.mirror, args.turn_standing, config.dt)
        .map_err(|_| crate::eval::turn_standing_error(args.turn_standing))?;
    let t_future = config.t_future();
    // Streamed: only the observed frames (and, for --render's ground truth, the frames after
    // them) are kept, so memory does not grow with the file.
    let span = FrameSpan {
        before: config.t_obs,
        after: if args.render.is_some() && args.at.is_some() {
            t_future
        } else {
            0
        },
        at: args.at,
    };
    let (tracks, _) = read_frames_path(&args.tracks, span).bad_input()?;
    let obs = observation(&tracks, config.t_obs, args.at, config.width).bad_input()?;
    let frame_step = most_common_step(&obs.frames);
    if obs.frames.windows(2).any(|w| w[1] - w[0] != frame_step) {
        let ids: Vec<String> = obs.frames.iter().map(|f| f.to_string()).collect();
        eprintln!(
            "visionnet: note: observed frame ids {} are unevenly spaced; they are taken as \
             consecutive steps of {} s, and predicted ids continue with the most common step {}",
            ids.join(", "),
            config.dt,
            frame_step
        );
    }
    if !obs.skipped.is_empty() {
        let ids: Vec<String> = obs.skipped.iter().map(|id| id.to_string()).collect();
        eprintln!(
            "visionnet: note: skipped agent(s) {} (not seen in all {} observed frames {}..={})",
            ids.join(", "),
            config.t_obs,
            obs.frames[0],
            obs.frames[config.t_obs - 1]
        );
    }
    let (scene, outputs, positions) = pool
        .install(|| -> visionnet_core::Result<_> {
            let scene = build_inputs(&config, &obs.agents)?;
            let outputs = model.forward(&scene.inputs)?;
            let direct = decode_world(&config, outputs.logits.view(), &scene.frames)?;
            let positions = views
                .average(&obs.agents, Prediction::positions(direct), t_future)?
                .positions;
            Ok((scene, outputs, positions))
        })
        .map_err(|e| Failure::from(anyhow::Error::new(e).context("prediction failed")))?;

    let last = *obs.frames.last().expect("t_obs >= 2 frames");
    let future_frames: Vec<i64> = (1..=t_future as i64)
        .map(|k| last + k * frame_step)
        .collect();
    let text = match args.format {
        Format::Csv => csv(&obs, &future_frames, &positions),
        Format::Json => json(&tracks, &obs, frame_step, &future_frames, &positions)?,
    };
    // Images first, output last: a run that fails leaves --out as it was.
    if let Some(dir) = &args.render {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
        let end = obs.start + config.t_obs;
        for (i, agent) in obs.agents.iter().enumerate() {
            let truth = ground_truth(&tracks, agent.id, end, &future_frames);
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
            let path = dir.join(format!("agent_{}.png", agent.id));
            write_atomic(&path, &png)?;
        }
        eprintln!(
            "visionnet: note: wrote {} image(s) to {}",
            obs.agents.len(),
            dir.display()
        );
    }
    match &args.out {
        Some(path) => write_atomic(path, text.as_bytes())?,
        None => {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            // A closed pipe (`| head`) is not an error worth a message.
            if let Err(e) = out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
                if e.kind() != std::io::ErrorKind::BrokenPipe {
                    return Err(anyhow::Error::new(e)
                        .context("writing standard output")
                        .into());
                }
            }
        }
    }

    Ok(())
}

/// The agent's positions in the frames that follow the observation, when the file has them
/// all with the expected ids.
fn ground_truth(tracks: &Tracks, agent: i64, end: usize, frames: &[i64]) -> Option<Vec<[f64; 2]>> {
    let range = end..end + frames.len();
    if range.end > tracks.frames.len() || tracks.frames[range.clone()] != *frames {
        return None;
    }
    tracks.positions(agent, range)
}

fn csv(obs: &Observation, frames: &[i64], positions: &[Vec<[f64; 2]>]) -> String {
    let mut rows: Vec<(i64, i64, [f64; 2])> = Vec::new();
    for (agent, track) in obs.agents.iter().zip(positions) {
        for (&frame, &p) in frames.iter().zip(track) {
            rows.push((frame, agent.id, p));
        }
    }
    rows.sort_by_key(|&(f, a, _)| (f, a));
    let mut text = String::from("frame,agent_id,x,y\n");
    for (f, a, p) in rows {
        let _ = writeln!(text, "{f},{a},{:.4},{:.4}", p[0], p[1]);
    }
    text
}

fn json(
    tracks: &Tracks,
    obs: &Observation,
    frame_step: i64,
    frames: &[i64],
    positions: &[Vec<[f64; 2]>],
) -> Result<String, Failure> {
    let agents: Vec<serde_json::Value> = obs
        .agents
        .iter()
        .zip(positions)
        .map(|(agent, track)| {
            serde_json::json!({
                "agent_id": agent.id,
                "observed": agent.positions,
                "predicted": track,
            })
        })
        .collect();
    let value = serde_json::json!({
        "source": tracks.name,
        "frame_step": frame_step,
        "observed_frames": obs.frames,
        "predicted_frames": frames,
        "skipped": obs.skipped,
        "agents": agents,
    });
    let mut text = serde_json::to_string_pretty(&value).map_err(anyhow::Error::from)?;
    text.push('\n');
    Ok(text)
}
