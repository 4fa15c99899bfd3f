//! Checkpoints: a safetensors file (the ecosystem's tensor container) holding f32 tensors
//! and string metadata, marked with a format name and version. Writes are atomic (a
//! temporary file in the same folder, synced, then renamed), so an interrupted run never
//! leaves a broken checkpoint; reads reject anything that is not a complete checkpoint of a
//! version this build understands, and bring older versions up to the current one
//! ([`Checkpoint::migrate`]).
//!
//! Damage is noticed: the metadata entry [`CHECKSUMS`] holds a CRC-32 of every other
//! metadata entry and of every tensor (its dtype, shape and bytes), checked on every load,
//! so a flipped bit or an edited value is refused naming the file and the entry or tensor.
//!
//! Versions: 1 (until the library redesign); 2, which records the scene's near and far
//! planes (`near`, `far`), so a model renders without its scene folder; 3, which adds the
//! checksums. Older files load as version 3: without the planes (readers then take them
//! from the scene) and, with a warning, unchecked.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use thiserror::Error;

pub const FORMAT: &str = "ndvg-checkpoint";
pub const VERSION: u32 = 3;
/// The metadata entry holding the checksums (JSON: `{"metadata": {key: crc}, "tensors":
/// {name: crc}}`, CRC-32 in hex).
pub const CHECKSUMS: &str = "checksums";
/// The oldest version this build reads (and migrates).
pub const OLDEST_VERSION: u32 = 1;

#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: not a readable safetensors file (truncated or corrupt?): {message}")]
    Corrupt { path: PathBuf, message: String },
    #[error("{path}: not an NDVG checkpoint (metadata 'format' is {found:?})")]
    NotACheckpoint {
        path: PathBuf,
        found: Option<String>,
    },
    #[error("{path}: checkpoint version {found} is not supported (this build reads versions {OLDEST_VERSION} to {VERSION})")]
    UnsupportedVersion { path: PathBuf, found: String },
    #[error("{path}: missing {what} '{name}'")]
    Missing {
        path: PathBuf,
        what: &'static str,
        name: String,
    },
    #[error("{path}: metadata '{key}' is invalid: {message}")]
    BadMeta {
        path: PathBuf,
        key: String,
        message: String,
    },
    #[error("{path}: tensor '{name}' {message}")]
    BadTensor {
        path: PathBuf,
        name: String,
        message: String,
    },
    #[error(
        "{path}: {what} '{name}' {message}; the file was changed or damaged after it was written"
    )]
    Damaged {
        path: PathBuf,
        what: &'static str,
        name: String,
        message: String,
    },
}

impl From<CheckpointError> for crate::NdvgError {
    fn from(e: CheckpointError) -> Self {
        crate::NdvgError::Checkpoint(Box::new(e))
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Checkpoint {
    /// Free-form metadata (stage, iteration, scene, config, box...); `format` and
    /// `version` are added on save.
    pub meta: BTreeMap<String, String>,
    pub tensors: Vec<NamedTensor>,
    /// Where it was loaded from (for error messages).
    pub path: PathBuf,
    /// Whether the file carried checksums (and so was checked); files of versions before 3
    /// did not.
    pub checksummed: bool,
}

/// The CRC-32 of one metadata entry.
fn meta_checksum(key: &str, value: &str) -> String {
    let mut h = crc32fast::Hasher::new();
    h.update(key.as_bytes());
    h.update(&[0]);
    h.update(value.as_bytes());
    format!("{:08x}", h.finalize())
}

/// The CRC-32 of one tensor: its dtype, shape and little-endian bytes.
fn tensor_checksum(dtype: &str, shape: &[usize], bytes: &[u8]) -> String {
    let mut h = crc32fast::Hasher::new();
    h.update(dtype.as_bytes());
    for &d in shape {
        h.update(&(d as u64).to_le_bytes());
    }
    h.update(bytes);
    format!("{:08x}", h.finalize())
}

/// The checksums a file carries, as [`CHECKSUMS`] holds them.
#[derive(Default, serde::Serialize, serde::Deserialize)]
struct Checksums {
    metadata: BTreeMap<String, String>,
    tensors: BTreeMap<String, String>,
}

impl Checksums {
    /// The file's checksums; `None` for a file written before they were.
    fn read(path: &Path, meta: &BTreeMap<String, String>) -> Result<Option<Self>, CheckpointError> {
        let Some(text) = meta.get(CHECKSUMS) else {
            return Ok(None);
        };
        serde_json::from_str(text)
            .map(Some)
            .map_err(|e| CheckpointError::Damaged {
                path: path.to_path_buf(),
                what: "metadata",
                name: CHECKSUMS.into(),
                message: format!("is not a valid checksum list ({e})"),
            })
    }

    /// Every metadata entry but the checksums themselves matches its checksum, and none is
    /// missing or added.
    fn check_metadata(
        &self,
        path: &Path,
        meta: &BTreeMap<String, String>,
    ) -> Result<(), CheckpointError> {
        let damaged = |name: &str, message: &str| CheckpointError::Damaged {
            path: path.to_path_buf(),
            what: "metadata",
            name: name.into(),
            message: message.into(),
        };
        for (key, value) in meta.iter().filter(|(k, _)| *k != CHECKSUMS) {
            match self.metadata.get(key) {
                Some(sum) if *sum == meta_checksum(key, value) => {}
                Some(_) => return Err(damaged(key, "does not match its checksum")),
                None => return Err(damaged(key, "has no checksum (it was added)")),
            }
        }
        if let Some(key) = self.metadata.keys().find(|k| !meta.contains_key(*k)) {
            return Err(damaged(key, "is missing"));
        }
        Ok(())
    }

    fn check_tensor(
        &self,
        path: &Path,
        name: &str,
        dtype: &str,
        shape: &[usize],
        bytes: &[u8],
    ) -> Result<(), CheckpointError> {
        let damaged = |message: &str| CheckpointError::Damaged {
            path: path.to_path_buf(),
            what: "tensor",
            name: name.into(),
            message: message.into(),
        };
        match self.tensors.get(name) {
            Some(sum) if *sum == tensor_checksum(dtype, shape, bytes) => Ok(()),
            Some(_) => Err(damaged("does not match its checksum")),
            None => Err(damaged("has no checksum (it was added)")),
        }
    }
}

impl Checkpoint {
    pub fn push(&mut self, name: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) {
        self.tensors.push(NamedTensor {
            name: name.into(),
            shape,
            data,
        });
    }

    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let io = |e: std::io::Error| CheckpointError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        for t in &self.tensors {
            if t.shape.iter().product::<usize>() != t.data.len() {
                return Err(CheckpointError::BadTensor {
                    path: path.to_path_buf(),
                    name: t.name.clone(),
                    message: format!("has {} values for shape {:?}", t.data.len(), t.shape),
                });
            }
            // A diverged model is never saved (the last good file stays).
            if let Some(message) = non_finite(&t.data) {
                return Err(CheckpointError::BadTensor {
                    path: path.to_path_buf(),
                    name: t.name.clone(),
                    message: format!("{message}; not saved"),
                });
            }
        }
        let bytes: Vec<Vec<u8>> = self
            .tensors
            .iter()
            .map(|t| bytemuck::cast_slice::<f32, u8>(&t.data).to_vec())
            .collect();
        let views = self
            .tensors
            .iter()
            .zip(&bytes)
            .map(|(t, b)| {
                TensorView::new(Dtype::F32, t.shape.clone(), b).map(|v| (t.name.clone(), v))
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| CheckpointError::Io {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let mut meta: BTreeMap<String, String> = self.meta.clone();
        meta.remove(CHECKSUMS);
        meta.insert("format".into(), FORMAT.into());
        meta.insert("version".into(), VERSION.to_string());
        let sums = Checksums {
            metadata: meta
                .iter()
                .map(|(k, v)| (k.clone(), meta_checksum(k, v)))
                .collect(),
            tensors: self
                .tensors
                .iter()
                .zip(&bytes)
                .map(|(t, b)| (t.name.clone(), tensor_checksum(F32, &t.shape, b)))
                .collect(),
        };
        let sums = serde_json::to_string(&sums).map_err(|e| CheckpointError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let mut meta: HashMap<String, String> = meta.into_iter().collect();
        meta.insert(CHECKSUMS.into(), sums);
        let data = safetensors::serialize(views, Some(meta)).map_err(|e| CheckpointError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(dir).map_err(io)?;
        let file_name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "checkpoint".into());
        let tmp = dir.join(format!(".{file_name}.tmp-{}", std::process::id()));
        let result = (|| {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(&data)?;
            f.sync_all()?;
            std::fs::rename(&tmp, path)
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result.map_err(io)
    }

    /// Only the metadata of the checkpoint at `path` (reads the header, not the tensors).
    pub fn load_meta(path: &Path) -> Result<BTreeMap<String, String>, CheckpointError> {
        use std::io::Read;
        let io = |e: std::io::Error| CheckpointError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let corrupt = |m: String| CheckpointError::Corrupt {
            path: path.to_path_buf(),
            message: m,
        };
        let mut f = std::fs::File::open(path).map_err(io)?;
        let mut len = [0u8; 8];
        f.read_exact(&mut len).map_err(|e| corrupt(e.to_string()))?;
        let n = u64::from_le_bytes(len);
        let file_len = f.metadata().map_err(io)?.len();
        if n > 100 << 20 || n + 8 > file_len {
            return Err(corrupt(format!(
                "header of {n} bytes in a file of {file_len}"
            )));
        }
        let mut header = vec![0u8; n as usize];
        f.read_exact(&mut header)
            .map_err(|e| corrupt(e.to_string()))?;
        let v: serde_json::Value =
            serde_json::from_slice(&header).map_err(|e| corrupt(e.to_string()))?;
        let meta: BTreeMap<String, String> = v
            .get("__metadata__")
            .and_then(|m| m.as_object())
            .map(|m| {
                m.iter()
                    .filter_map(|(k, v)| v.as_str().map(|s| (k.clone(), s.to_string())))
                    .collect()
            })
            .unwrap_or_default();
        Self::check_format(path, &meta)?;
        if let Some(sums) = Checksums::read(path, &meta)? {
            sums.check_metadata(path, &meta)?;
        }
        Ok(meta)
    }

    fn check_format(path: &Path, meta: &BTreeMap<String, String>) -> Result<(), CheckpointError> {
        let format = meta.get("format").cloned();
        if format.as_deref() != Some(FORMAT) {
            return Err(CheckpointError::NotACheckpoint {
                path: path.to_path_buf(),
                found: format,
            });
        }
        match meta.get("version") {
            Some(v)
                if v.parse::<u32>()
                    .is_ok_and(|v| (OLDEST_VERSION..=VERSION).contains(&v)) =>
            {
                Ok(())
            }
            Some(v) => Err(CheckpointError::UnsupportedVersion {
                path: path.to_path_buf(),
                found: v.clone(),
            }),
            None => Err(CheckpointError::Missing {
                path: path.to_path_buf(),
                what: "metadata",
                name: "version".into(),
            }),
        }
    }

    pub fn load(path: &Path) -> Result<Self, CheckpointError> {
        let bytes = std::fs::read(path).map_err(|e| CheckpointError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let corrupt = |e: safetensors::SafeTensorError| CheckpointError::Corrupt {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(corrupt)?;
        let meta: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        Self::check_format(path, &meta)?;
        let sums = Checksums::read(path, &meta)?;
        match &sums {
            Some(sums) => sums.check_metadata(path, &meta)?,
            None => log::warn!("{}: written before checkpoints carried checksums (version {}): damage to it cannot be noticed", path.display(), meta.get("version").map_or("?", String::as_str)),
        }
        let st = SafeTensors::deserialize(&bytes).map_err(corrupt)?;
        let mut tensors = Vec::new();
        let mut named = st.tensors();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, view) in named {
            if view.dtype() != Dtype::F32 {
                return Err(CheckpointError::BadTensor {
                    path: path.to_path_buf(),
                    name,
                    message: format!("has dtype {:?}, expected F32", view.dtype()),
                });
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if let Some(message) = non_finite(&data) {
                return Err(CheckpointError::BadTensor {
                    path: path.to_path_buf(),
                    name,
                    message,
                });
            }
            // Checked on the file's own bytes (no copy of them).
            if let Some(sums) = &sums {
                sums.check_tensor(path, &name, F32, view.shape(), view.data())?;
            }
            tensors.push(NamedTensor {
                name,
                shape: view.shape().to_vec(),
                data,
            });
        }
        if let Some(name) = sums.as_ref().and_then(|s| {
            s.tensors
                .keys()
                .find(|n| !tensors.iter().any(|t| &t.name == *n))
        }) {
            return Err(CheckpointError::Damaged {
                path: path.to_path_buf(),
                what: "tensor",
                name: name.clone(),
                message: "is missing".into(),
            });
        }
        let mut c = Self {
            meta,
            tensors,
            path: path.to_path_buf(),
            checksummed: sums.is_some(),
        };
        c.migrate();
        Ok(c)
    }

    /// Brings a checkpoint of an older version up to [`VERSION`] in memory, recording the
    /// version it came from under `migrated_from`.
    pub fn migrate(&mut self) {
        let found: u32 = self
            .meta
            .get("version")
            .and_then(|v| v.parse().ok())
            .unwrap_or(VERSION);
        if found < VERSION {
            // 1 -> 2: nothing moves; the near and far planes that version 2 records are
            // unknown and stay absent (readers fall back to the scene's). 2 -> 3: the
            // checksums were not there to check ([`Self::checksummed`] is false).
            self.meta.insert("migrated_from".into(), found.to_string());
            self.meta.insert("version".into(), VERSION.to_string());
        }
    }

    /// The version the file was written in (before any migration).
    pub fn written_version(&self) -> u32 {
        self.meta
            .get("migrated_from")
            .or(self.meta.get("version"))
            .and_then(|v| v.parse().ok())
            .unwrap_or(VERSION)
    }

    /// The tensor `name`, which must have `shape`.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<&NamedTensor, CheckpointError> {
        let t = self
            .tensors
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| CheckpointError::Missing {
                path: self.path.clone(),
                what: "tensor",
                name: name.into(),
            })?;
        if t.shape != shape {
            return Err(CheckpointError::BadTensor {
                path: self.path.clone(),
                name: name.into(),
                message: format!("has shape {:?}, expected {shape:?}", t.shape),
            });
        }
        Ok(t)
    }

    /// The tensor `name` with whatever shape it has.
    pub fn tensor_any(&self, name: &str) -> Result<&NamedTensor, CheckpointError> {
        self.tensors
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| CheckpointError::Missing {
                path: self.path.clone(),
                what: "tensor",
                name: name.into(),
            })
    }

    /// Metadata `key` parsed as JSON into `T`.
    pub fn meta_json<T: serde::de::DeserializeOwned>(
        &self,
        key: &str,
    ) -> Result<T, CheckpointError> {
        serde_json::from_str(self.get_meta(key)?).map_err(|e| CheckpointError::BadMeta {
            path: self.path.clone(),
            key: key.into(),
            message: e.to_string(),
        })
    }

    pub fn get_meta(&self, key: &str) -> Result<&str, CheckpointError> {
        self.meta
            .get(key)
            .map(|s| s.as_str())
            .ok_or_else(|| CheckpointError::Missing {
                path: self.path.clone(),
                what: "metadata",
                name: key.into(),
            })
    }
}

/// The dtype every tensor is stored in, as the checksums name it.
const F32: &str = "F32";

/// Where `data` holds NaN or an infinity, a message saying how many and the first index.
fn non_finite(data: &[f32]) -> Option<String> {
    let first = data.iter().position(|v| !v.is_finite())?;
    let count = data.iter().filter(|v| !v.is_finite()).count();
    Some(format!(
        "holds {count} non-finite values (the first, {}, at index {first})",
        data[first]
    ))
}
