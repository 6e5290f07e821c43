//! From observed tracks to per-target network inputs ([`NetworkInputs`], SPEC §2-4).
//!
//! Every agent is a target, in input order. For target `i` the interaction pairs are agent `i`
//! itself (always) and every other agent whose observed positions all lie inside `i`'s grid
//! (the range filter of SPEC §3); pair rows are grouped by target in increasing target order,
//! agents in input order within a target. Rasterisation runs in parallel over targets on the
//! current rayon pool; the result does not depend on the number of threads.

use ndarray::{Array2, Array3, Array4};
use rayon::prelude::*;

use crate::config::{Config, FutureFrame};
use crate::data::AgentHistory;
use crate::error::{Error, Result};
use crate::frame::{Grid, TargetFrame};
use crate::inputs::{GroundTruth, NetworkInputs};
use crate::kinematics::{motion_states, travel, MotionState};
use crate::raster::{draw_basic_dis, draw_noise_dis, draw_ogm};

/// Network inputs and the frame of each target (to map outputs back to the world).
#[derive(Debug, Clone)]
pub struct SceneInputs {
    pub inputs: NetworkInputs,
    /// `frames[i]`: the frame of target `i`.
    pub frames: Vec<TargetFrame>,
}

fn check_agents(config: &Config, agents: &[AgentHistory]) -> Result<()> {
    for (k, a) in agents.iter().enumerate() {
        let name = || format!("agents[{k}] (id {})", a.id);
        if a.positions.len() != config.t_obs {
            return Err(Error::invalid(
                name(),
                format!(
                    "{} observed positions, t_obs = {}",
                    a.positions.len(),
                    config.t_obs
                ),
            ));
        }
        if a.positions.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::invalid(name(), "position is NaN or infinite"));
        }
        if !(a.width.is_finite() && a.width > 0.0) {
            return Err(Error::invalid(
                name(),
                format!("width {} must be positive", a.width),
            ));
        }
    }
    Ok(())
}

/// Builds the network inputs of every agent as a target.
pub fn build_inputs(config: &Config, agents: &[AgentHistory]) -> Result<SceneInputs> {
    build_inputs_for(config, agents, None)
}

/// Builds the network inputs of the agents `targets` (indices into `agents`, in that order;
/// `None`: every agent), every agent of `agents` still a neighbour. Target `k` of the result
/// is `agents[targets[k]]`, with the same inputs it has in [`build_inputs`].
pub fn build_inputs_for(
    config: &Config,
    agents: &[AgentHistory],
    targets: Option<&[usize]>,
) -> Result<SceneInputs> {
    config.validate()?;
    check_agents(config, agents)?;
    if let Some(&bad) = targets.and_then(|t| t.iter().find(|&&i| i >= agents.len())) {
        return Err(Error::invalid(
            "targets",
            format!("index {bad} is past the {} agents", agents.len()),
        ));
    }
    let all: Vec<usize>;
    let targets = match targets {
        Some(t) => t,
        None => {
            all = (0..agents.len()).collect();
            &all
        }
    };
    let t_obs = config.t_obs;
    let grid = Grid::new(config);
    let n_cells = grid.size * grid.size;
    let step_len = t_obs * n_cells;

    let states: Vec<Vec<MotionState>> = agents
        .iter()
        .map(|a| motion_states(&a.positions, config.dt))
        .collect();
    let frames: Vec<TargetFrame> = targets
        .iter()
        .map(|&i| {
            let p = &agents[i].positions;
            let frame = TargetFrame::new(p[t_obs - 1], states[i][t_obs - 1].theta);
            match config.future_frame {
                FutureFrame::Target => frame,
                // The last observed step in the target frame (along x whenever the target
                // moved at least 1e-3 m in it): step t's map is centred on p_T + t (p_T - p_{T-1}),
                // the constant-velocity prediction.
                FutureFrame::ConstantVelocity => {
                    // p_{T-1} in the frame whose origin is p_T: minus the last step.
                    let back = frame.to_local(p[t_obs - 2]);
                    frame.with_advance([-back[0], -back[1]])
                }
            }
        })
        .collect();

    // Pairs (target, agent) after the range filter; `i` counts targets, `j` agents.
    let mut pairs: Vec<(usize, usize)> = Vec::new();
    let mut self_pair = Vec::with_capacity(targets.len());
    for (i, (frame, &own)) in frames.iter().zip(targets).enumerate() {
        for (j, a) in agents.iter().enumerate() {
            if j == own {
                self_pair.push(pairs.len());
                pairs.push((i, j));
            } else if a
                .positions
                .iter()
                .all(|&p| grid.contains(frame.to_local(p)))
            {
                pairs.push((i, j));
            }
        }
    }
    let n = targets.len();
    let p = pairs.len();

    let mut ogm = Array4::<f32>::zeros((n, t_obs, grid.size, grid.size));
    let mut basic = Array4::<f32>::zeros((p, t_obs, grid.size, grid.size));
    let mut noise = Array4::<f32>::zeros((p, t_obs, grid.size, grid.size));
    let mut features = Array3::<f32>::zeros((p, t_obs, 6));
    ogm.as_slice_mut()
        .expect("fresh array is contiguous")
        .par_chunks_mut(step_len)
        .zip(targets.par_iter().zip(frames.par_iter()))
        .for_each(|(out, (&own, frame))| {
            for (t, &pos) in agents[own].positions.iter().enumerate() {
                draw_ogm(
                    &grid,
                    &mut out[t * n_cells..(t + 1) * n_cells],
                    frame.to_local(pos),
                );
            }
        });

    let dt = config.dt;
    let extent = config.extent_m;
    let basic_slice = basic.as_slice_mut().expect("contiguous");
    let noise_slice = noise.as_slice_mut().expect("contiguous");
    let feature_slice = features.as_slice_mut().expect("contiguous");
    basic_slice
        .par_chunks_mut(step_len)
        .zip(noise_slice.par_chunks_mut(step_len))
        .zip(feature_slice.par_chunks_mut(t_obs * 6))
        .zip(pairs.par_iter())
        .for_each(|(((b, d), f), &(i, j))| {
            let frame = &frames[i];
            let agent = &agents[j];
            for (t, (&pos, s)) in agent.positions.iter().zip(&states[j]).enumerate() {
                let q = frame.to_local(pos);
                let theta = frame.angle_to_local(s.theta);
                let mu = travel(s, dt);
                let cells = t * n_cells..(t + 1) * n_cells;
                draw_basic_dis(&grid, &mut b[cells.clone()], q, theta, mu, agent.width);
                draw_noise_dis(&grid, &mut d[cells], q, theta, mu);
                let row = [
                    q[0] / extent,
                    q[1] / extent,
                    s.v,
                    s.a,
                    theta.cos(),
                    theta.sin(),
                ];
                for (k, v) in row.into_iter().enumerate() {
                    f[t * 6 + k] = v as f32;
                }
            }
        });

    Ok(SceneInputs {
        inputs: NetworkInputs {
            ogm,
            features,
            basic_dis: basic,
            noise_dis: noise,
            pair_target: pairs.iter().map(|&(i, _)| i).collect(),
            self_pair,
        },
        frames,
    })
}

/// The ground truth of SPEC §6: future OGMs `O_gt` `[N, T, H, W]` in the frame and on the grid
/// of each target's predicted maps ([`TargetFrame::future_to_local`], [`Grid::future`]), the
/// range indicator `valid` `[N, T]` (1 where the ground-truth position lies in that grid), and,
/// where the predicted maps are not in the target frame on the observed grid, the same OGMs there
/// for `L_d` (Eq. 23 compares them with the GDAS, which stays in the target frame).
pub fn build_ground_truth(
    config: &Config,
    frames: &[TargetFrame],
    futures: &[Vec<[f64; 2]>],
) -> Result<GroundTruth> {
    let t = config.t_future();
    if frames.len() != futures.len() {
        return Err(Error::shape("futures", &[frames.len()], &[futures.len()]));
    }
    for (i, f) in futures.iter().enumerate() {
        if f.len() != t {
            return Err(Error::shape(format!("futures[{i}]"), &[t], &[f.len()]));
        }
        if f.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                format!("futures[{i}]"),
                "NaN or infinite position",
            ));
        }
    }
    let grid = Grid::future(config);
    let (ogm, valid) = draw_futures(&grid, t, frames, futures, TargetFrame::future_to_local);
    let moved = config.future_frame != FutureFrame::Target || grid != Grid::new(config);
    let ogm_d = moved.then(|| {
        let at_rest = |f: &TargetFrame, _s: usize, p: [f64; 2]| f.to_local(p);
        draw_futures(&Grid::new(config), t, frames, futures, at_rest).0
    });
    Ok(GroundTruth { ogm, valid, ogm_d })
}

/// Future OGMs `[N, T, H, W]` on `grid`, future step `s` of target `i` drawn at
/// `place(frames[i], s, world position)`, and the range indicator `[N, T]` on that grid.
fn draw_futures(
    grid: &Grid,
    t: usize,
    frames: &[TargetFrame],
    futures: &[Vec<[f64; 2]>],
    place: impl Fn(&TargetFrame, usize, [f64; 2]) -> [f64; 2] + Sync,
) -> (Array4<f32>, Array2<f32>) {
    let n_cells = grid.size * grid.size;
    let n = frames.len();
    let mut ogm = Array4::<f32>::zeros((n, t, grid.size, grid.size));
    let mut valid = Array2::<f32>::zeros((n, t));
    ogm.as_slice_mut()
        .expect("contiguous")
        .par_chunks_mut(t * n_cells)
        .zip(valid.as_slice_mut().expect("contiguous").par_chunks_mut(t))
        .zip(frames.par_iter().zip(futures.par_iter()))
        .for_each(|((out, ok), (frame, future))| {
            for (s, &pos) in future.iter().enumerate() {
                let q = place(frame, s, pos);
                draw_ogm(grid, &mut out[s * n_cells..(s + 1) * n_cells], q);
                ok[s] = if grid.contains(q) { 1.0 } else { 0.0 };
            }
        });
    (ogm, valid)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// An agent walking a straight line: 8 positions from `start`, `step` apart.
    pub(crate) fn line(id: i64, start: [f64; 2], step: [f64; 2]) -> AgentHistory {
        AgentHistory {
            id: id.into(),
            positions: (0..8)
                .map(|t| [start[0] + step[0] * t as f64, start[1] + step[1] * t as f64])
                .collect(),
            width: 0.5,
        }
    }

    #[test]
    fn a_subset_of_targets_has_the_inputs_it_has_among_all() {
        use ndarray::{s, Axis};
        let config = Config::compact();
        let agents = vec![
            line(1, [0.0, 0.0], [0.4, 0.0]),
            line(2, [0.0, 2.0], [0.4, 0.1]),
            line(3, [1.0, -1.0], [0.0, 0.0]),
            line(4, [100.0, 0.0], [0.0, 0.4]),
        ];
        let all = build_inputs(&config, &agents).unwrap();
        let some = build_inputs_for(&config, &agents, Some(&[2, 0])).unwrap();
        some.inputs.validate(8, 64).unwrap();
        for (k, &i) in [2usize, 0].iter().enumerate() {
            assert_eq!(some.frames[k], all.frames[i]);
            assert_eq!(
                some.inputs.ogm.index_axis(Axis(0), k),
                all.inputs.ogm.index_axis(Axis(0), i)
            );
            // The target's pairs, in the same order, with the same rasters and features.
            let rows = |x: &SceneInputs, t: usize| -> Vec<usize> {
                (0..x.inputs.num_pairs())
                    .filter(|&p| x.inputs.pair_target[p] == t)
                    .collect()
            };
            let (mine, theirs) = (rows(&some, k), rows(&all, i));
            assert_eq!(mine.len(), theirs.len());
            for (&p, &q) in mine.iter().zip(&theirs) {
                assert_eq!(
                    some.inputs.basic_dis.slice(s![p, .., .., ..]),
                    all.inputs.basic_dis.slice(s![q, .., .., ..])
                );
                assert_eq!(
                    some.inputs.noise_dis.slice(s![p, .., .., ..]),
                    all.inputs.noise_dis.slice(s![q, .., .., ..])
                );
                assert_eq!(
                    some.inputs.features.slice(s![p, .., ..]),
                    all.inputs.features.slice(s![q, .., ..])
                );
            }
            assert_eq!(
                some.inputs.self_pair[k] - mine[0],
                all.inputs.self_pair[i] - theirs[0]
            );
        }
        let err = build_inputs_for(&config, &agents, Some(&[4])).unwrap_err();
        assert!(err.to_string().contains("index 4"), "{err}");
    }

    #[test]
    fn pairs_follow_the_range_filter() {
        let config = Config::compact();
        let agents = vec![
            line(1, [0.0, 0.0], [0.4, 0.0]),
            line(2, [0.0, 2.0], [0.4, 0.0]),
            line(3, [100.0, 0.0], [0.0, 0.4]),
        ];
        let s = build_inputs(&config, &agents).unwrap();
        let inputs = &s.inputs;
        inputs.validate(8, 64).unwrap();
        assert_eq!(inputs.pair_target, vec![0, 0, 1, 1, 2]);
        // Agents keep input order within a target: target 1's own row comes after agent 0's.
        assert_eq!(inputs.self_pair, vec![0, 3, 4]);
        // Target 0 moves along +x: its frame is the world translated to (2.8, 0).
        assert!((s.frames[0].heading).abs() < 1e-12);
        let f: Vec<f32> = inputs.features.slice(ndarray::s![1, 7, ..]).to_vec();
        assert!((f[0] as f64 - 0.0).abs() < 1e-6 && (f[1] as f64 - 2.0 / 16.0).abs() < 1e-6);
        assert!((f[2] - 1.0).abs() < 1e-6 && f[3].abs() < 1e-6 && (f[4] - 1.0).abs() < 1e-6);
        // The target's own last OGM peaks at the origin cell (16, 32) of its grid.
        assert!(inputs.ogm[[0, 7, 16, 32]] > 0.7);
        let max = inputs.basic_dis.iter().cloned().fold(0f32, f32::max);
        assert_eq!(max, 1.0);
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let config = Config::compact();
        let agents: Vec<_> = (0..6)
            .map(|k| line(k, [k as f64, 0.5 * k as f64], [0.3, 0.1 * k as f64]))
            .collect();
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| build_inputs(&config, &agents).unwrap())
        };
        let (a, b) = (run(1), run(3));
        assert_eq!(a.inputs.basic_dis, b.inputs.basic_dis);
        assert_eq!(a.inputs.noise_dis, b.inputs.noise_dis);
        assert_eq!(a.inputs.features, b.inputs.features);
        assert_eq!(a.inputs.ogm, b.inputs.ogm);
    }

    #[test]
    fn ground_truth_marks_out_of_range_steps() {
        let config = Config::compact();
        let frames = vec![TargetFrame::new([0.0, 0.0], 0.0)];
        let future: Vec<[f64; 2]> = (1..=12).map(|t| [t as f64, 0.0]).collect();
        let gt = build_ground_truth(&config, &frames, &[future]).unwrap();
        let valid: Vec<f32> = gt.valid.iter().cloned().collect();
        assert_eq!(valid[..11], [1.0; 11]);
        assert_eq!(valid[11], 0.0); // x = 12 m is past (1 - anchor) E = 12 m
        assert!(gt.ogm[[0, 0, 20, 32]] > 0.7);
        assert!(build_ground_truth(&config, &frames, &[vec![]]).is_err());
    }

    #[test]
    fn maps_anchored_on_constant_velocity_put_a_straight_walker_at_their_origin() {
        use crate::decode::decode_world;
        let mut config = Config::compact();
        config.future_frame = FutureFrame::ConstantVelocity;
        config.future_anchor = Some(0.5);
        let step = [0.3, -0.2];
        let agents = vec![line(1, [2.0, 1.0], step), line(2, [0.0, 3.0], [0.0, 0.0])];
        let s = build_inputs(&config, &agents).unwrap();
        // The mover's maps move on by its last step (along local x); the stander's stay put.
        let a = s.frames[0].advance;
        assert!(
            (a[0] - 0.3f64.hypot(0.2)).abs() < 1e-9 && a[1].abs() < 1e-9,
            "{a:?}"
        );
        assert_eq!(s.frames[1].advance, [0.0, 0.0]);
        let t = config.t_future();
        let future = |p: [f64; 2], d: [f64; 2]| -> Vec<[f64; 2]> {
            (1..=t)
                .map(|k| [p[0] + d[0] * k as f64, p[1] + d[1] * k as f64])
                .collect()
        };
        let last = agents[0].positions[7];
        let cv = future(last, step);
        let futures = vec![cv.clone(), future(agents[1].positions[7], [0.0, 0.0])];
        let gt = build_ground_truth(&config, &s.frames, &futures).unwrap();
        // Constant velocity is the origin of every step's map: the corner of cells 31/32 on a
        // centred grid; every step is in range, however far the walker has gone.
        assert!(gt.valid.iter().all(|&v| v == 1.0));
        for k in 0..t {
            for i in 0..2 {
                assert!(gt.ogm[[i, k, 31, 31]] > 0.7 && gt.ogm[[i, k, 32, 32]] > 0.7);
            }
        }
        // L_d's copy is the target frame on the observed grid, as without the option.
        let still: Vec<TargetFrame> = s.frames.iter().map(|f| f.with_advance([0.0; 2])).collect();
        let plain = build_ground_truth(&Config::compact(), &still, &futures).unwrap();
        assert!(plain.ogm_d.is_none());
        assert_eq!(gt.ogm_d.as_ref().unwrap(), &plain.ogm);
        // Maps peaked on their origin decode to exactly the constant-velocity prediction.
        let logits = gt.ogm.mapv(|v| (v + 1e-12).ln());
        let world = decode_world(&config, logits.view(), &s.frames).unwrap();
        for (k, p) in cv.iter().enumerate() {
            let q = world[0][k];
            assert!(
                (q[0] - p[0]).hypot(q[1] - p[1]) < 1e-3,
                "step {k}: {q:?} vs {p:?}"
            );
        }
    }

    #[test]
    fn bad_agents_are_rejected() {
        let config = Config::compact();
        let mut a = line(1, [0.0, 0.0], [0.1, 0.0]);
        a.positions.pop();
        assert!(build_inputs(&config, &[a]).is_err());
        let mut a = line(1, [0.0, 0.0], [0.1, 0.0]);
        a.positions[3][0] = f64::NAN;
        assert!(build_inputs(&config, &[a]).is_err());
    }
}
