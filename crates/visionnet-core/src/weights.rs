//! Loading a weights file exported by the PyTorch reference (SPEC §8): safetensors holding the
//! `state_dict` under its own names (float32), with `__metadata__` keys `format` =
//! `visionnet`, `format_version`, `config` (JSON of [`Config`]) and `training` (JSON).
//!
//! Layers take their tensors through a [`Vars`] view with a name prefix (`vars.pp("encode_k")`),
//! so the names used in Rust are exactly the PyTorch keys. After the model is built,
//! [`WeightStore::finish`] rejects tensors nobody asked for. Every failure names the file and
//! the tensor; nothing here panics on a bad file.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use ndarray::{Array1, Array2, Array4, ArrayD, IxDyn};
use safetensors::{Dtype, SafeTensors};

use crate::config::{Config, FORMAT_VERSION, OLDEST_FORMAT_VERSION};
use crate::error::{Error, Result};

/// A tensor of a weights file, decoded to `f32`.
#[derive(Debug, Clone)]
struct StoredTensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

/// The decoded contents of one weights file.
#[derive(Debug)]
pub struct WeightStore {
    file: String,
    config: Config,
    format_version: u32,
    training: serde_json::Value,
    tensors: BTreeMap<String, StoredTensor>,
    taken: RefCell<BTreeSet<String>>,
}

impl WeightStore {
    /// Reads and decodes a weights file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// Decodes a weights file held in memory; `file` names it in errors.
    pub fn from_bytes(bytes: &[u8], file: &str) -> Result<Self> {
        let format_err = |reason: String| Error::WeightsFormat {
            file: file.to_string(),
            reason,
        };
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| format_err(format!("not a readable safetensors file ({e})")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| format_err(format!("not a readable safetensors file ({e})")))?;

        let meta = header.metadata().clone().unwrap_or_default();
        let meta_err = |key: &str, reason: String| Error::Metadata {
            file: file.to_string(),
            key: key.to_string(),
            reason,
        };
        let get = |key: &str| {
            meta.get(key)
                .ok_or_else(|| meta_err(key, "missing".to_string()))
        };
        let format = get("format")?;
        if format != "visionnet" {
            return Err(meta_err(
                "format",
                format!("expected `visionnet`, got `{format}`"),
            ));
        }
        let version_text = get("format_version")?;
        let format_version: u32 = version_text.trim().parse().map_err(|_| {
            meta_err(
                "format_version",
                format!("not an integer: `{version_text}`"),
            )
        })?;
        if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&format_version) {
            return Err(meta_err(
                "format_version",
                format!("this engine reads versions {OLDEST_FORMAT_VERSION} to {FORMAT_VERSION}, the file is version {format_version}"),
            ));
        }
        let config =
            Config::from_json(get("config")?).map_err(|e| meta_err("config", e.to_string()))?;
        let training = match meta.get("training") {
            Some(text) => serde_json::from_str(text)
                .map_err(|e| meta_err("training", format!("invalid JSON: {e}")))?,
            None => return Err(meta_err("training", "missing".to_string())),
        };
        let known = ["format", "format_version", "config", "training"];
        if let Some(unknown) = meta.keys().find(|k| !known.contains(&k.as_str())) {
            return Err(meta_err(unknown, "unknown metadata key".to_string()));
        }

        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            // A step counter of BatchNorm, not a weight (STYLE.md): ignored wherever it appears.
            if name.ends_with("num_batches_tracked") {
                continue;
            }
            if view.dtype() != Dtype::F32 {
                return Err(Error::DtypeMismatch {
                    name: format!("weights {file}: tensor `{name}`"),
                    expected: "F32".into(),
                    got: format!("{:?}", view.dtype()),
                });
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            if let Some(pos) = data.iter().position(|v| !v.is_finite()) {
                return Err(Error::invalid(
                    format!("weights {file}: tensor `{name}`"),
                    format!("value {} at flat index {pos} is not finite", data[pos]),
                ));
            }
            tensors.insert(
                name.to_string(),
                StoredTensor {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        Ok(Self {
            file: file.to_string(),
            config,
            format_version,
            training,
            tensors,
            taken: RefCell::new(BTreeSet::new()),
        })
    }

    /// The model configuration of the file.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The `format_version` metadata.
    pub fn format_version(&self) -> u32 {
        self.format_version
    }

    /// The `training` metadata.
    pub fn training(&self) -> &serde_json::Value {
        &self.training
    }

    /// The file name used in errors.
    pub fn file(&self) -> &str {
        &self.file
    }

    /// A view on the whole state dict.
    pub fn root(&self) -> Vars<'_> {
        Vars {
            store: self,
            prefix: String::new(),
        }
    }

    /// Number of scalars of every tensor whose name starts with `prefix`.
    pub fn count_parameters(&self, prefix: &str) -> usize {
        self.tensors
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .filter(|(k, _)| !k.ends_with("running_mean") && !k.ends_with("running_var"))
            .map(|(_, t)| t.data.len())
            .sum()
    }

    /// Fails when the file holds tensors the model never asked for.
    pub fn finish(&self) -> Result<()> {
        let taken = self.taken.borrow();
        let extra: Vec<String> = self
            .tensors
            .keys()
            .filter(|k| !taken.contains(*k))
            .cloned()
            .collect();
        if extra.is_empty() {
            Ok(())
        } else {
            Err(Error::ExtraTensors {
                file: self.file.clone(),
                names: extra,
            })
        }
    }

    fn take(&self, name: &str, expected: &[usize]) -> Result<ArrayD<f32>> {
        let t = self.tensors.get(name).ok_or_else(|| Error::MissingTensor {
            file: self.file.clone(),
            name: name.to_string(),
        })?;
        if t.shape != expected {
            return Err(Error::shape(
                format!("weights {}: tensor `{name}`", self.file),
                expected,
                &t.shape,
            ));
        }
        self.taken.borrow_mut().insert(name.to_string());
        ArrayD::from_shape_vec(IxDyn(&t.shape), t.data.clone())
            .map_err(|e| Error::invalid(name, e.to_string()))
    }
}

/// A prefixed view on a [`WeightStore`], like `VarBuilder::pp` in candle.
#[derive(Clone)]
pub struct Vars<'a> {
    store: &'a WeightStore,
    prefix: String,
}

impl<'a> Vars<'a> {
    /// The view one level down: `vars.pp("encoder").name("conv1")` is `encoder.conv1`.
    pub fn pp(&self, sub: &str) -> Vars<'a> {
        Vars {
            store: self.store,
            prefix: self.name(sub),
        }
    }

    /// Full state-dict key of `sub` under this prefix.
    pub fn name(&self, sub: &str) -> String {
        if self.prefix.is_empty() {
            sub.to_string()
        } else {
            format!("{}.{sub}", self.prefix)
        }
    }

    /// The prefix of this view (for error messages and layer names).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// A tensor of four dimensions of exactly `shape`.
    pub fn tensor4(&self, sub: &str, shape: [usize; 4]) -> Result<Array4<f32>> {
        let name = self.name(sub);
        self.store
            .take(&name, &shape)?
            .into_dimensionality()
            .map_err(|e| Error::invalid(name, e.to_string()))
    }

    /// A tensor of two dimensions of exactly `shape`.
    pub fn tensor2(&self, sub: &str, shape: [usize; 2]) -> Result<Array2<f32>> {
        let name = self.name(sub);
        self.store
            .take(&name, &shape)?
            .into_dimensionality()
            .map_err(|e| Error::invalid(name, e.to_string()))
    }

    /// A vector of exactly `len` values.
    pub fn tensor1(&self, sub: &str, len: usize) -> Result<Array1<f32>> {
        let name = self.name(sub);
        self.store
            .take(&name, &[len])?
            .into_dimensionality()
            .map_err(|e| Error::invalid(name, e.to_string()))
    }
}
