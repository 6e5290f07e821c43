//! Timing program for the comparison harness (`bench/compare.py`); not a user tool.
//!
//! ```text
//! bench_predict prepare <preset> <agents> <seed> <inputs.safetensors>
//!     synthetic walkers -> scene::build_inputs -> the network inputs (and the agents' tracks)
//! bench_predict csv <preset> <agents> <seed> <tracks.csv>
//!     the same walkers as a tracks file (`frame,agent_id,x,y`, frames 10 apart), to time
//!     the `visionnet` binary on the harness's scene
//! bench_predict time <weights> <inputs> <threads> <iters> [logits.bin|-] [warmup]
//!     median of `VisionNet::forward` (after `warmup` untimed passes, default 1) and of
//!     `VisionNet::predict_scene`, and every timed forward, as one JSON line
//! bench_predict serve <weights> <inputs> <threads> <warmup> [logits.bin|-]
//!     `warmup` untimed forwards, then "ready"; then one timed forward per line read from
//!     stdin, its milliseconds printed at once; at the end of stdin the last logits are
//!     written (the harness's `--interleave`)
//! bench_predict sgemm <threads> <n> <iters>
//!     square sgemm GFLOP/s with the engine's GEMM (`threads` independent GEMMs in parallel)
//! bench_predict kernels <weights> <targets> <threads> <iters>
//!     GFLOP/s of the heaviest convolutions on this preset's shapes (the decoders' last two
//!     layers on `targets` images, the K-nets' transposed convolutions on `6 targets` pairs),
//!     one JSON line each
//! bench_predict stages <weights> <inputs> <threads> <iters>
//!     milliseconds per forward of each stage and layer (build with `--features profile`)
//! ```

/// Same allocator as the `visionnet` binary and `visionnet_py`, so the harness times what users run.
#[global_allocator]
static GLOBAL: visionnet_alloc::Allocator = visionnet_alloc::Allocator;

use std::collections::HashMap;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use ndarray::{Array3, Array4};
use rayon::prelude::*;
use safetensors::{serialize, Dtype, SafeTensors};
use visionnet_core::config::Config;
use visionnet_core::data::AgentHistory;
use visionnet_core::inputs::NetworkInputs;
use visionnet_core::kernels::{sgemm, Conv2d, ConvTranspose2d};
use visionnet_core::model::VisionNet;
use visionnet_core::scene::build_inputs;
use visionnet_core::threads::build_pool;

#[path = "../benches/walkers.rs"]
mod walkers;
use walkers::walkers;

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn tracks_csv(preset: &str, agents: usize, seed: u64, out: &str) -> Result<()> {
    let config = Config::preset(preset)?;
    let tracks = walkers(&config, agents, seed);
    let mut text = String::from("frame,agent_id,x,y\n");
    for step in 0..config.t_obs {
        for a in &tracks {
            let [x, y] = a.positions[step];
            text += &format!("{},{},{x:.6},{y:.6}\n", 10 * step, a.id);
        }
    }
    std::fs::write(out, text).with_context(|| format!("writing {out}"))
}

fn prepare(preset: &str, agents: usize, seed: u64, out: &str) -> Result<()> {
    let config = Config::preset(preset)?;
    let tracks = walkers(&config, agents, seed);
    let scene = build_inputs(&config, &tracks)?;
    let x = &scene.inputs;
    let idx =
        |v: &[usize]| -> Vec<u8> { v.iter().flat_map(|&i| (i as i64).to_le_bytes()).collect() };
    let positions: Vec<f64> = tracks
        .iter()
        .flat_map(|a| a.positions.iter().flatten().copied())
        .collect();
    let mut data: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![
        (
            "ogm".into(),
            Dtype::F32,
            x.ogm.shape().to_vec(),
            f32_bytes(x.ogm.as_slice().unwrap()),
        ),
        (
            "features".into(),
            Dtype::F32,
            x.features.shape().to_vec(),
            f32_bytes(x.features.as_slice().unwrap()),
        ),
        (
            "basic_dis".into(),
            Dtype::F32,
            x.basic_dis.shape().to_vec(),
            f32_bytes(x.basic_dis.as_slice().unwrap()),
        ),
        (
            "noise_dis".into(),
            Dtype::F32,
            x.noise_dis.shape().to_vec(),
            f32_bytes(x.noise_dis.as_slice().unwrap()),
        ),
        (
            "pair_target".into(),
            Dtype::I64,
            vec![x.pair_target.len()],
            idx(&x.pair_target),
        ),
        (
            "self_pair".into(),
            Dtype::I64,
            vec![x.self_pair.len()],
            idx(&x.self_pair),
        ),
    ];
    data.push((
        "positions".into(),
        Dtype::F64,
        vec![agents, config.t_obs, 2],
        positions.iter().flat_map(|v| v.to_le_bytes()).collect(),
    ));
    let views: Vec<(String, safetensors::tensor::TensorView)> = data
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            Ok((
                name.clone(),
                safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes)?,
            ))
        })
        .collect::<Result<_>>()?;
    let meta: HashMap<String, String> = [
        ("preset".to_string(), preset.to_string()),
        ("agents".to_string(), agents.to_string()),
        ("pairs".to_string(), x.num_pairs().to_string()),
    ]
    .into();
    std::fs::write(out, serialize(views, Some(meta))?)?;
    println!(
        "{{\"agents\": {agents}, \"pairs\": {}, \"preset\": \"{preset}\"}}",
        x.num_pairs()
    );
    Ok(())
}

fn tensor<'a>(st: &'a SafeTensors, name: &str) -> Result<(Vec<usize>, &'a [u8])> {
    let t = st.tensor(name).with_context(|| format!("tensor {name}"))?;
    Ok((t.shape().to_vec(), t.data()))
}

fn read_f32(st: &SafeTensors, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
    let (shape, data) = tensor(st, name)?;
    Ok((
        shape,
        data.chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect(),
    ))
}

fn read_index(st: &SafeTensors, name: &str) -> Result<Vec<usize>> {
    let (_, data) = tensor(st, name)?;
    Ok(data
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as usize)
        .collect())
}

fn load_inputs(bytes: &[u8]) -> Result<(NetworkInputs, Vec<AgentHistory>)> {
    let st = SafeTensors::deserialize(bytes)?;
    let four = |name: &str| -> Result<Array4<f32>> {
        let (s, v) = read_f32(&st, name)?;
        Ok(Array4::from_shape_vec((s[0], s[1], s[2], s[3]), v)?)
    };
    let (fs, fv) = read_f32(&st, "features")?;
    let inputs = NetworkInputs {
        ogm: four("ogm")?,
        features: Array3::from_shape_vec((fs[0], fs[1], fs[2]), fv)?,
        basic_dis: four("basic_dis")?,
        noise_dis: four("noise_dis")?,
        pair_target: read_index(&st, "pair_target")?,
        self_pair: read_index(&st, "self_pair")?,
    };
    let (ps, pdata) = tensor(&st, "positions")?;
    let pos: Vec<f64> = pdata
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let agents = (0..ps[0])
        .map(|i| AgentHistory {
            id: (i as i64).into(),
            positions: (0..ps[1])
                .map(|t| [pos[(i * ps[1] + t) * 2], pos[(i * ps[1] + t) * 2 + 1]])
                .collect(),
            width: 0.5,
        })
        .collect();
    Ok((inputs, agents))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if !n.is_multiple_of(2) {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn timed<T>(iters: usize, mut f: impl FnMut() -> T) -> Vec<f64> {
    (0..iters)
        .map(|_| {
            let t0 = Instant::now();
            std::hint::black_box(f());
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect()
}

fn time(
    weights: &str,
    inputs: &str,
    threads: usize,
    iters: usize,
    logits_out: Option<&str>,
    warmup: usize,
) -> Result<()> {
    let model = VisionNet::from_file(weights.as_ref())?;
    let bytes = std::fs::read(inputs)?;
    let (inputs, agents) = load_inputs(&bytes)?;
    let mut agents = agents;
    for a in &mut agents {
        a.width = model.config().width;
    }
    let pool = build_pool(Some(threads))?;
    let (forward_ms, scene_ms, logits) = pool.install(|| -> Result<_> {
        let warm = model.forward(&inputs)?;
        for _ in 1..warmup {
            model.forward(&inputs)?;
        }
        let forward_ms = timed(iters, || model.forward(&inputs).unwrap());
        let scene_ms = timed(iters.div_ceil(2).max(1), || {
            model.predict_scene(&agents).unwrap()
        });
        Ok((forward_ms, scene_ms, warm.logits))
    })?;
    if let Some(path) = logits_out {
        std::fs::write(path, f32_bytes(logits.as_slice().unwrap()))?;
    }
    let each: Vec<String> = forward_ms.iter().map(|t| format!("{t:.3}")).collect();
    println!(
        "{{\"median_ms\": {:.4}, \"min_ms\": {:.4}, \"scene_median_ms\": {:.4}, \"iters\": {iters}, \"warmup\": {warmup}, \"times_ms\": [{}]}}",
        median(forward_ms.clone()),
        forward_ms.iter().cloned().fold(f64::INFINITY, f64::min),
        median(scene_ms),
        each.join(", "),
    );
    Ok(())
}

/// The harness's interleaved timing: see the module docs.
fn serve(
    weights: &str,
    inputs: &str,
    threads: usize,
    warmup: usize,
    logits_out: Option<&str>,
) -> Result<()> {
    use std::io::{BufRead, Write};
    let model = VisionNet::from_file(weights.as_ref())?;
    let bytes = std::fs::read(inputs)?;
    let (inputs, _) = load_inputs(&bytes)?;
    let pool = build_pool(Some(threads))?;
    let last = pool.install(|| -> Result<_> {
        let mut last = model.forward(&inputs)?;
        for _ in 1..warmup {
            last = model.forward(&inputs)?;
        }
        let mut out = std::io::stdout().lock();
        writeln!(out, "ready")?;
        out.flush()?;
        for line in std::io::stdin().lock().lines() {
            line?;
            let t0 = Instant::now();
            last = model.forward(&inputs)?;
            writeln!(out, "{:.4}", t0.elapsed().as_secs_f64() * 1e3)?;
            out.flush()?;
        }
        Ok(last)
    })?;
    if let Some(path) = logits_out {
        std::fs::write(path, f32_bytes(last.logits.as_slice().unwrap()))?;
    }
    Ok(())
}

/// Per-stage milliseconds per forward, slowest first (nested stages overlap their parents).
fn stages(weights: &str, inputs: &str, threads: usize, iters: usize) -> Result<()> {
    if !cfg!(feature = "profile") {
        bail!("`stages` needs the profiler: build with `--features profile`");
    }
    let model = VisionNet::from_file(weights.as_ref())?;
    let bytes = std::fs::read(inputs)?;
    let (inputs, _) = load_inputs(&bytes)?;
    let pool = build_pool(Some(threads))?;
    let (forward_ms, mut totals) = pool.install(|| -> Result<_> {
        model.forward(&inputs)?;
        visionnet_core::profile::take();
        let forward_ms = timed(iters, || model.forward(&inputs).unwrap());
        Ok((forward_ms, visionnet_core::profile::take()))
    })?;
    totals.sort_by_key(|t| std::cmp::Reverse(t.1));
    println!(
        "forward median {:.2} ms over {iters} runs at {threads} thread(s)",
        median(forward_ms)
    );
    println!("{:>10}  {:>6}  stage", "ms/forward", "calls");
    for (name, total, calls) in totals {
        let ms = total.as_secs_f64() * 1e3 / iters as f64;
        println!("{ms:>10.2}  {:>6}  {name}", calls / iters);
    }
    Ok(())
}

fn sgemm_peak(threads: usize, n: usize, iters: usize) -> Result<()> {
    let a: Vec<f32> = (0..n * n).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..n * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let pool = build_pool(Some(threads))?;
    // `threads` row blocks of one GEMM, one per worker.
    let rows = n.div_ceil(threads);
    let mut c = vec![0.0f32; n * n];
    let ms = pool.install(|| {
        timed(iters, || {
            c.par_chunks_mut(rows * n).enumerate().for_each(|(i, dst)| {
                let m = dst.len() / n;
                sgemm(m, n, n, &a[i * rows * n..], n, &b, n, dst, n, false);
            })
        })
    });
    let best = ms.iter().cloned().fold(f64::INFINITY, f64::min);
    let gflops = 2.0 * (n as f64).powi(3) / (median(ms) * 1e-3) / 1e9;
    let best_gflops = 2.0 * (n as f64).powi(3) / (best * 1e-3) / 1e9;
    println!("{{\"gflops\": {gflops:.2}, \"best_gflops\": {best_gflops:.2}}}");
    Ok(())
}

fn kernels(weights: &str, targets: usize, threads: usize, iters: usize) -> Result<()> {
    let model = VisionNet::from_file(weights.as_ref())?;
    let c = model.config().clone();
    let pool = build_pool(Some(threads))?;
    let g = c.grid;
    let [_, w1, w2] = c.dec_widths;
    let t = c.t_future();
    let fill = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 37) % 101) as f32 / 101.0 - 0.3)
            .collect()
    };
    let conv_out = Conv2d::new(
        "conv_out",
        Array4::from_shape_vec((t, w2, 3, 3), fill(t * w2 * 9))?,
        Some(ndarray::Array1::from_vec(fill(t))),
        1,
        1,
        1,
    )?;
    let deconv3 = ConvTranspose2d::new(
        "deconv3",
        Array4::from_shape_vec((w1, w2, 4, 4), fill(w1 * w2 * 16))?,
        Some(ndarray::Array1::from_vec(fill(w2))),
        2,
        1,
    )?;
    let x_conv = Array4::from_shape_vec((targets, w2, g, g), fill(targets * w2 * g * g))?;
    let x_deconv =
        Array4::from_shape_vec((targets, w1, g / 2, g / 2), fill(targets * w1 * g * g / 4))?;
    let report = |name: String, flops: u64, ms: Vec<f64>| {
        let best = ms.iter().copied().fold(f64::INFINITY, f64::min);
        let med = median(ms);
        println!(
            "{{\"kernel\": \"{name}\", \"median_ms\": {med:.4}, \"gflops\": {:.2}, \"best_gflops\": {:.2}}}",
            flops as f64 / (med * 1e-3) / 1e9,
            flops as f64 / (best * 1e-3) / 1e9
        );
    };
    pool.install(|| -> Result<()> {
        conv_out.forward(x_conv.view())?;
        let ms = timed(iters, || conv_out.forward(x_conv.view()).unwrap());
        report(
            format!("conv2d_c{w2}_o{t}_h{g}_k3_n{targets}"),
            conv_out.flops(g, g) * targets as u64,
            ms,
        );
        deconv3.forward(x_deconv.view())?;
        let ms = timed(iters, || deconv3.forward(x_deconv.view()).unwrap());
        report(
            format!("conv_transpose2d_c{w1}_o{w2}_h{}_k4_n{targets}", g / 2),
            deconv3.flops(g / 2, g / 2) * targets as u64,
            ms,
        );
        // The K-nets' transposed convolutions (`SPEC` §5), once per pair: the first on every
        // pair at once, the last image by image as Eq. 14's pass calls it.
        let pairs = 6 * targets;
        let (q, to) = (g / 4, c.t_obs);
        let knet1 = ConvTranspose2d::new(
            "knet.deconv1",
            Array4::from_shape_vec((2 * to, to / 2, 4, 4), fill(2 * to * to / 2 * 16))?,
            Some(ndarray::Array1::from_vec(fill(to / 2))),
            2,
            1,
        )?;
        let x_knet1 = Array4::from_shape_vec((pairs, 2 * to, q, q), fill(pairs * 2 * to * q * q))?;
        knet1.forward(x_knet1.view())?;
        let ms = timed(iters, || knet1.forward(x_knet1.view()).unwrap());
        report(
            format!("conv_transpose2d_c{}_o{}_h{q}_k4_n{pairs}", 2 * to, to / 2),
            knet1.flops(q, q) * pairs as u64,
            ms,
        );
        let knet2 = ConvTranspose2d::new(
            "knet.deconv2",
            Array4::from_shape_vec((to / 2, to, 4, 4), fill(to / 2 * to * 16))?,
            Some(ndarray::Array1::from_vec(fill(to))),
            2,
            1,
        )?;
        let x_knet2 = fill(pairs * to / 2 * 4 * q * q);
        let image = to / 2 * 4 * q * q;
        let mut out = vec![0.0f32; to * 16 * q * q];
        let ms = timed(iters, || {
            for p in 0..pairs {
                knet2
                    .forward_image_into(
                        &x_knet2[p * image..][..image],
                        2 * q,
                        2 * q,
                        false,
                        &mut out,
                    )
                    .unwrap();
            }
        });
        report(
            format!(
                "conv_transpose2d_c{}_o{to}_h{}_k4_n{pairs}_by_image",
                to / 2,
                2 * q
            ),
            knet2.flops(2 * q, 2 * q) * pairs as u64,
            ms,
        );
        Ok(())
    })
}

/// The default action for SIGPIPE (end the process quietly), as C programs have: Rust starts
/// programs with it ignored, so `println!` to a closed pipe (`bench_predict kernels ... |
/// head`) would panic.
#[cfg(target_os = "linux")]
fn quiet_on_closed_pipe() {
    extern "C" {
        fn signal(signum: i32, handler: usize) -> usize;
    }
    const SIGPIPE: i32 = 13;
    const SIG_DFL: usize = 0;
    // SAFETY: restores the default disposition of one signal; no handler runs Rust code.
    unsafe {
        signal(SIGPIPE, SIG_DFL);
    }
}

#[cfg(not(target_os = "linux"))]
fn quiet_on_closed_pipe() {}

fn main() -> Result<()> {
    quiet_on_closed_pipe();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let a = |i: usize| -> Result<&str> {
        args.get(i)
            .map(String::as_str)
            .with_context(|| format!("missing argument {i}; see the module docs"))
    };
    // An optional output path: absent, empty or `-` for none.
    let path_at = |i: usize| {
        args.get(i)
            .map(String::as_str)
            .filter(|p| !p.is_empty() && *p != "-")
    };
    match a(0)? {
        "prepare" => prepare(a(1)?, a(2)?.parse()?, a(3)?.parse()?, a(4)?),
        "csv" => tracks_csv(a(1)?, a(2)?.parse()?, a(3)?.parse()?, a(4)?),
        "time" => time(
            a(1)?,
            a(2)?,
            a(3)?.parse()?,
            a(4)?.parse()?,
            path_at(5),
            args.get(6)
                .map(|w| w.parse())
                .transpose()?
                .unwrap_or(1)
                .max(1),
        ),
        "serve" => serve(a(1)?, a(2)?, a(3)?.parse()?, a(4)?.parse()?, path_at(5)),
        "stages" => stages(a(1)?, a(2)?, a(3)?.parse()?, a(4)?.parse()?),
        "sgemm" => sgemm_peak(a(1)?.parse()?, a(2)?.parse()?, a(3)?.parse()?),
        "kernels" => kernels(a(1)?, a(2)?.parse()?, a(3)?.parse()?, a(4)?.parse()?),
        other => bail!("unknown command `{other}`; see the module docs"),
    }
}
