//! End-to-end `VisionNet::predict_scene` (rasterisation, forward, decoding) on scenes of
//! synthetic walkers, both presets (the parity-fixture weights), on the default rayon pool.
use std::hint::black_box;
use std::path::PathBuf;

use criterion::Criterion;
use visionnet_core::config::Config;
use visionnet_core::model::VisionNet;
use visionnet_core::scene::AgentHistory;

/// `n` walkers on a plaza at about 0.06 agents per m², as in examples/bench_predict.rs.
fn walkers(config: &Config, n: usize) -> Vec<AgentHistory> {
    let mut state = 0x2545F4914F6CDD1Du64 ^ n as u64;
    let mut next = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let side = (n as f64 / 0.06).sqrt().max(8.0);
    (0..n)
        .map(|id| {
            let mut p = [next() * side, next() * side];
            let heading = next() * std::f64::consts::TAU;
            let speed = 0.8 + 0.8 * next();
            let positions = (0..config.t_obs)
                .map(|_| {
                    let here = p;
                    p[0] += speed * config.dt * heading.cos();
                    p[1] += speed * config.dt * heading.sin();
                    here
                })
                .collect();
            AgentHistory {
                id: id as i64,
                positions,
                width: config.width,
            }
        })
        .collect()
}

pub fn bench(c: &mut Criterion) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    for preset in ["compact", "paper"] {
        let weights = root.join(format!(
            "tests/fixtures/network_{preset}.weights.safetensors"
        ));
        let model = VisionNet::from_file(&weights).unwrap();
        for n in [1, 10, 50] {
            let agents = walkers(model.config(), n);
            c.bench_function(&format!("predict_scene_{preset}_agents{n}"), |b| {
                b.iter(|| black_box(model.predict_scene(black_box(&agents)).unwrap()))
            });
        }
    }
}
