//! Safetensors files on disk: atomic writes (temporary sibling, fsync, rename) and validated reads
//! that turn every malformed file into an error naming the file and the tensor.
//!
//! Shared by the parameter store, the optimizer state, the replay buffer and the dataset format.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use safetensors::tensor::{Dtype, SafeTensors, TensorView, View};

use crate::error::{LearnerError, Result};

#[cfg(target_endian = "big")]
compile_error!("the learner's file formats view f32 columns as little-endian bytes");

/// The bytes of an f32 column as safetensors stores them (little-endian, checked at compile time).
pub(crate) fn f32_bytes(values: &[f32]) -> &[u8] {
    bytemuck::cast_slice(values)
}

/// A safetensors view of a row-major f32 column.
pub(crate) fn f32_view<'a>(values: &'a [f32], shape: Vec<usize>) -> Result<TensorView<'a>> {
    TensorView::new(Dtype::F32, shape, f32_bytes(values))
        .map_err(|e| LearnerError::Invalid(format!("f32 tensor view: {e}")))
}

/// A safetensors view of a u8 column.
pub(crate) fn u8_view(values: &[u8], shape: Vec<usize>) -> Result<TensorView<'_>> {
    TensorView::new(Dtype::U8, shape, values)
        .map_err(|e| LearnerError::Invalid(format!("u8 tensor view: {e}")))
}

fn io_err(path: &Path, source: std::io::Error) -> LearnerError {
    LearnerError::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub(crate) fn bad_file(path: &Path, message: impl Into<String>) -> LearnerError {
    LearnerError::BadFile {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn temp_path(path: &Path) -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "file".to_string());
    path.with_file_name(format!(".{name}.tmp-{}-{n}", std::process::id()))
}

/// Writes `tensors` and `metadata` as a safetensors file at `path`, atomically: the data goes to a
/// temporary sibling that is flushed to disk and then renamed over `path`, so a reader sees either
/// the old file or the complete new one.
pub(crate) fn write_safetensors<V: View>(
    path: &Path,
    tensors: Vec<(String, V)>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let tmp = temp_path(path);
    let result = (|| {
        safetensors::tensor::serialize_to_file(tensors, Some(metadata), &tmp)
            .map_err(|e| bad_file(path, format!("cannot serialize: {e}")))?;
        let f = fs::OpenOptions::new()
            .write(true)
            .open(&tmp)
            .map_err(|e| io_err(&tmp, e))?;
        f.sync_all().map_err(|e| io_err(&tmp, e))?;
        fs::rename(&tmp, path).map_err(|e| io_err(path, e))?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            // Make the rename itself durable; not every platform lets a directory be opened.
            if let Ok(d) = fs::File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// A safetensors file read into memory.
pub(crate) struct StFile {
    pub path: PathBuf,
    bytes: Vec<u8>,
}

/// A parsed safetensors file: its tensors and its `__metadata__` map.
pub(crate) struct StContent<'a> {
    pub path: &'a Path,
    pub tensors: SafeTensors<'a>,
    pub metadata: HashMap<String, String>,
}

impl StFile {
    pub fn read(path: &Path) -> Result<StFile> {
        let bytes = fs::read(path).map_err(|e| io_err(path, e))?;
        Ok(StFile {
            path: path.to_path_buf(),
            bytes,
        })
    }

    pub fn from_bytes(bytes: Vec<u8>, origin: &Path) -> StFile {
        StFile {
            path: origin.to_path_buf(),
            bytes,
        }
    }

    /// Parses the header and checks that every tensor lies inside the file.
    pub fn parse(&self) -> Result<StContent<'_>> {
        let (_, header) = SafeTensors::read_metadata(&self.bytes)
            .map_err(|e| bad_file(&self.path, format!("not a valid safetensors file: {e}")))?;
        let tensors = SafeTensors::deserialize(&self.bytes)
            .map_err(|e| bad_file(&self.path, format!("not a valid safetensors file: {e}")))?;
        let metadata = header.metadata().clone().unwrap_or_default();
        Ok(StContent {
            path: &self.path,
            tensors,
            metadata,
        })
    }
}

impl StContent<'_> {
    /// The view of tensor `name`, checking dtype and shape (`None` in `shape` accepts any length
    /// along that axis). Returns the view and its actual shape.
    pub fn view(
        &self,
        name: &str,
        dtypes: &[Dtype],
        shape: &[Option<usize>],
    ) -> Result<TensorView<'_>> {
        let v = self
            .tensors
            .tensor(name)
            .map_err(|_| bad_file(self.path, format!("tensor `{name}` is missing")))?;
        if !dtypes.contains(&v.dtype()) {
            return Err(bad_file(
                self.path,
                format!(
                    "tensor `{name}` has dtype {:?}, expected one of {dtypes:?}",
                    v.dtype()
                ),
            ));
        }
        let ok = v.shape().len() == shape.len()
            && v.shape()
                .iter()
                .zip(shape)
                .all(|(d, want)| want.is_none_or(|w| *d == w));
        if !ok {
            let want: Vec<String> = shape
                .iter()
                .map(|d| d.map_or("N".to_string(), |d| d.to_string()))
                .collect();
            return Err(bad_file(
                self.path,
                format!(
                    "tensor `{name}` has shape {:?}, expected [{}]",
                    v.shape(),
                    want.join(", ")
                ),
            ));
        }
        Ok(v)
    }

    /// An f32 tensor as a row-major vector, rejecting NaN and infinities (naming the first).
    pub fn f32_column(
        &self,
        name: &str,
        shape: &[Option<usize>],
    ) -> Result<(Vec<f32>, Vec<usize>)> {
        let v = self.view(name, &[Dtype::F32], shape)?;
        let values: Vec<f32> = v
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(i) = values.iter().position(|x| !x.is_finite()) {
            return Err(bad_file(
                self.path,
                format!(
                    "tensor `{name}` holds a non-finite value ({}) at flat index {i}",
                    values[i]
                ),
            ));
        }
        Ok((values, v.shape().to_vec()))
    }

    /// A flag tensor (u8 or bool, or f32 holding 0/1) as 0/1 bytes.
    pub fn flag_column(&self, name: &str, len: usize) -> Result<Vec<u8>> {
        let v = self.view(name, &[Dtype::U8, Dtype::BOOL, Dtype::F32], &[Some(len)])?;
        let flags: Vec<u8> = match v.dtype() {
            Dtype::F32 => v
                .data()
                .chunks_exact(4)
                .map(|c| {
                    let x = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    if x == 0.0 {
                        0
                    } else if x == 1.0 {
                        1
                    } else {
                        2
                    }
                })
                .collect(),
            _ => v.data().to_vec(),
        };
        if let Some(i) = flags.iter().position(|&f| f > 1) {
            return Err(bad_file(
                self.path,
                format!("tensor `{name}` must hold 0 or 1, row {i} does not"),
            ));
        }
        Ok(flags)
    }

    /// A required metadata entry.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| bad_file(self.path, format!("metadata entry `{key}` is missing")))
    }

    /// A required metadata entry parsed as a number.
    pub fn meta_parse<T: std::str::FromStr>(&self, key: &str) -> Result<T>
    where
        T::Err: std::fmt::Display,
    {
        let s = self.meta(key)?;
        s.parse::<T>()
            .map_err(|e| bad_file(self.path, format!("metadata entry `{key}` = {s:?}: {e}")))
    }
}
