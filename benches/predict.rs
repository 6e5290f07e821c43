//! End-to-end `VisionNet::predict_scene` (rasterisation, forward, decoding) on scenes of
//! synthetic walkers, both presets (the parity-fixture weights), on the default rayon pool.
use std::hint::black_box;
use std::path::PathBuf;

use criterion::Criterion;
use visionnet_core::model::VisionNet;

use crate::walkers::walkers;

pub fn bench(c: &mut Criterion) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    for preset in ["compact", "paper"] {
        let weights = root.join(format!(
            "tests/fixtures/network_{preset}.weights.safetensors"
        ));
        let model = VisionNet::from_file(&weights).unwrap();
        for n in [1, 10, 50] {
            let agents = walkers(model.config(), n, n as u64);
            c.bench_function(&format!("predict_scene_{preset}_agents{n}"), |b| {
                b.iter(|| black_box(model.predict_scene(black_box(&agents)).unwrap()))
            });
        }
    }
}
