//! The weights loader on damaged files: every case is an error naming the tensor or the
//! problem, never a panic. The files are made here by editing the shipped model
//! (`weights/visionnet-compact.safetensors`).

use std::collections::HashMap;

use safetensors::tensor::TensorView;
use safetensors::{serialize, Dtype, SafeTensors};
use visionnet_core::model::VisionNet;

const SHIPPED: &[u8] = include_bytes!("../weights/visionnet-compact.safetensors");

/// Re-serialises the shipped file after `edit` changes its tensors and metadata.
fn edited(
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut HashMap<String, String>),
) -> Vec<u8> {
    let st = SafeTensors::deserialize(SHIPPED).unwrap();
    let (_, header) = SafeTensors::read_metadata(SHIPPED).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
        .iter()
        .map(|(n, v)| {
            (
                n.to_string(),
                v.dtype(),
                v.shape().to_vec(),
                v.data().to_vec(),
            )
        })
        .collect();
    edit(&mut tensors, &mut meta);
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    serialize(views, Some(meta)).unwrap()
}

fn error_of(bytes: &[u8]) -> String {
    match VisionNet::from_bytes(bytes, "w.safetensors") {
        Ok(_) => panic!("loaded a damaged file"),
        Err(e) => e.to_string(),
    }
}

fn assert_mentions(err: &str, words: &[&str]) {
    for w in words {
        assert!(err.contains(w), "error `{err}` does not mention `{w}`");
    }
}

#[test]
fn shipped_file_loads() {
    let model = VisionNet::from_bytes(SHIPPED, "shipped").unwrap();
    assert_eq!(model.config().preset, "compact");
    let counts = model.parameter_counts();
    assert_eq!(counts.len(), 2);
    assert!(counts.iter().all(|(_, n)| *n > 10_000), "{counts:?}");
}

#[test]
fn truncated_file() {
    for cut in [0, 3, 8, 100, SHIPPED.len() / 2, SHIPPED.len() - 1] {
        let err = error_of(&SHIPPED[..cut]);
        assert_mentions(&err, &["w.safetensors", "safetensors"]);
    }
}

#[test]
fn not_safetensors() {
    let err = error_of(b"frame,agent_id,x,y\n1,2,3,4\n");
    assert_mentions(&err, &["not a readable safetensors file"]);
}

#[test]
fn missing_tensor() {
    let bytes = edited(|t, _| t.retain(|(n, ..)| n != "prediction.decode_p.conv_out.bias"));
    assert_mentions(
        &error_of(&bytes),
        &["missing tensor", "prediction.decode_p.conv_out.bias"],
    );
}

#[test]
fn extra_tensor() {
    let bytes = edited(|t, _| t.push(("prediction.bogus".into(), Dtype::F32, vec![2], vec![0; 8])));
    assert_mentions(&error_of(&bytes), &["unexpected", "prediction.bogus"]);
}

#[test]
fn wrong_shape() {
    let bytes = edited(|t, _| {
        let e = t
            .iter_mut()
            .find(|(n, ..)| n == "interaction.c_p.bias")
            .unwrap();
        e.2 = vec![4, 2];
    });
    assert_mentions(
        &error_of(&bytes),
        &["interaction.c_p.bias", "expected shape [8]", "[4, 2]"],
    );
}

#[test]
fn wrong_dtype() {
    let bytes = edited(|t, _| {
        let e = t
            .iter_mut()
            .find(|(n, ..)| n == "interaction.c_p.bias")
            .unwrap();
        e.1 = Dtype::I32;
    });
    assert_mentions(&error_of(&bytes), &["interaction.c_p.bias", "F32", "I32"]);
}

#[test]
fn nan_value() {
    let bytes = edited(|t, _| {
        let e = t
            .iter_mut()
            .find(|(n, ..)| n == "interaction.c_p.bias")
            .unwrap();
        e.3[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert_mentions(&error_of(&bytes), &["interaction.c_p.bias", "not finite"]);
}

#[test]
fn missing_metadata() {
    for key in ["format", "format_version", "config", "training"] {
        let bytes = edited(|_, m| {
            m.remove(key);
        });
        assert_mentions(&error_of(&bytes), &[key, "missing"]);
    }
}

#[test]
fn unknown_metadata_and_unsupported_config() {
    let bytes = edited(|_, m| {
        m.insert("colour".into(), "blue".into());
    });
    assert_mentions(&error_of(&bytes), &["colour", "unknown"]);

    let bytes = edited(|_, m| {
        m.insert("format_version".into(), "99".into());
    });
    assert_mentions(&error_of(&bytes), &["format_version", "99"]);

    let bytes = edited(|_, m| {
        let c = m["config"]
            .replace("\"grid\": 64", "\"grid\": 60")
            .replace("\"grid\":64", "\"grid\":60");
        m.insert("config".into(), c);
    });
    assert_mentions(&error_of(&bytes), &["config", "grid = 60"]);

    let bytes = edited(|_, m| {
        let c = m["config"]
            .replace("\"t_obs\": 8, ", "")
            .replace("\"t_obs\":8,", "");
        m.insert("config".into(), c);
    });
    assert_mentions(&error_of(&bytes), &["config", "t_obs"]);
}

#[test]
fn batchnorm_step_counter_is_ignored() {
    let bytes = edited(|t, _| {
        t.push((
            "prediction.encode_p.stem_bn.num_batches_tracked".into(),
            Dtype::I64,
            vec![],
            vec![0; 8],
        ))
    });
    VisionNet::from_bytes(&bytes, "w").unwrap();
}
