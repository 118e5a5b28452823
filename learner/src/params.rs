//! The parameter registry: named candle [`Var`]s in a stable insertion order, so a network's
//! weights can be found by name, saved and restored bit for bit, copied into target networks and
//! stepped by an optimizer that keeps its state per name.
//!
//! One store usually holds one optimizer group (all critics, or one flow network). Names are
//! `prefix.layer.kind` as [`crate::nn::Mlp`] chooses them; the order is the order of insertion.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{safetensors::Load, DType, Device, Tensor, Var};

use crate::error::{ensure, invalid, Context, Result};
use crate::io::{bad_file, write_safetensors, StFile};

/// Named, ordered trainable parameters of one dtype on one device.
///
/// `Clone` shares the variables (both handles see every update); [`ParamStore::deep_copy`] makes
/// new storage.
#[derive(Clone)]
pub struct ParamStore {
    dtype: DType,
    device: Device,
    entries: Vec<(String, Var)>,
    index: HashMap<String, usize>,
}

impl std::fmt::Debug for ParamStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ParamStore")
            .field("dtype", &self.dtype)
            .field(
                "params",
                &self
                    .entries
                    .iter()
                    .map(|(n, v)| (n, v.dims().to_vec()))
                    .collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl ParamStore {
    /// An empty store; `dtype` must be F32 or F64.
    pub fn new(dtype: DType, device: &Device) -> Result<ParamStore> {
        ensure!(
            matches!(dtype, DType::F32 | DType::F64),
            "parameters must be F32 or F64, got {dtype:?}"
        );
        Ok(ParamStore {
            dtype,
            device: device.clone(),
            entries: Vec::new(),
            index: HashMap::new(),
        })
    }

    /// An empty F32 store on the CPU.
    pub fn cpu_f32() -> ParamStore {
        ParamStore {
            dtype: DType::F32,
            device: Device::Cpu,
            entries: Vec::new(),
            index: HashMap::new(),
        }
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Total number of scalar parameters.
    pub fn num_elements(&self) -> usize {
        self.entries.iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// Registers `value` (converted to the store's dtype and device) as parameter `name`.
    pub fn insert(&mut self, name: &str, value: &Tensor) -> Result<Var> {
        ensure!(!name.is_empty(), "a parameter needs a name");
        ensure!(
            !self.index.contains_key(name),
            "parameter `{name}` is already registered"
        );
        let value = value
            .to_dtype(self.dtype)
            .and_then(|t| t.to_device(&self.device))
            .and_then(|t| t.contiguous())
            .with_ctx(|| format!("converting parameter `{name}`"))?;
        // `Var::from_tensor` would alias a tensor that already is a variable: always copy.
        let var = Var::from_tensor(&value.copy().with_ctx(|| format!("copying `{name}`"))?)
            .with_ctx(|| format!("registering parameter `{name}`"))?;
        self.index.insert(name.to_string(), self.entries.len());
        self.entries.push((name.to_string(), var.clone()));
        Ok(var)
    }

    pub fn get(&self, name: &str) -> Option<&Var> {
        self.index.get(name).map(|&i| &self.entries[i].1)
    }

    /// Parameter `name`, which must exist with exactly `shape`.
    pub fn require(&self, name: &str, shape: &[usize]) -> Result<Var> {
        let v = self
            .get(name)
            .ok_or_else(|| invalid(format!("parameter `{name}` is not in the store")))?;
        ensure!(
            v.dims() == shape,
            "parameter `{name}` has shape {:?}, expected {shape:?}",
            v.dims()
        );
        Ok(v.clone())
    }

    /// (name, variable) in insertion order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.entries.iter().map(|(n, v)| (n.as_str(), v))
    }

    pub fn names(&self) -> Vec<&str> {
        self.entries.iter().map(|(n, _)| n.as_str()).collect()
    }

    pub fn vars(&self) -> Vec<Var> {
        self.entries.iter().map(|(_, v)| v.clone()).collect()
    }

    /// A new store with the same names and copied values (new storage: stepping one leaves the
    /// other alone). This is how target networks start.
    pub fn deep_copy(&self) -> Result<ParamStore> {
        let mut out = ParamStore::new(self.dtype, &self.device)?;
        for (name, var) in self.iter() {
            out.insert(name, var.as_tensor())?;
        }
        Ok(out)
    }

    /// Checks that `other` has the same names, in the same order, with the same shapes and dtype.
    pub fn check_same_layout(&self, other: &ParamStore) -> Result<()> {
        ensure!(
            self.dtype == other.dtype,
            "parameter stores differ in dtype ({:?} vs {:?})",
            self.dtype,
            other.dtype
        );
        ensure!(
            self.len() == other.len(),
            "parameter stores differ in size ({} vs {} parameters)",
            self.len(),
            other.len()
        );
        for ((na, va), (nb, vb)) in self.iter().zip(other.iter()) {
            ensure!(na == nb, "parameter stores differ: `{na}` vs `{nb}`");
            ensure!(
                va.dims() == vb.dims(),
                "parameter `{na}` has shape {:?} here and {:?} there",
                va.dims(),
                vb.dims()
            );
        }
        Ok(())
    }

    /// Overwrites every parameter with the value of the same-named one in `source` (hard update).
    pub fn copy_from(&self, source: &ParamStore) -> Result<()> {
        self.check_same_layout(source)?;
        for ((name, dst), (_, src)) in self.iter().zip(source.iter()) {
            let value = src
                .as_tensor()
                .copy()
                .with_ctx(|| format!("copying `{name}`"))?;
            dst.set(&value).with_ctx(|| format!("setting `{name}`"))?;
        }
        Ok(())
    }

    /// Detached copies of every value, in order (a snapshot: later steps do not change it).
    pub fn snapshot(&self) -> Result<Vec<(String, Tensor)>> {
        self.iter()
            .map(|(n, v)| {
                Ok((
                    n.to_string(),
                    v.as_tensor()
                        .detach()
                        .copy()
                        .with_ctx(|| format!("snapshot of `{n}`"))?,
                ))
            })
            .collect()
    }

    /// Sets every parameter from `(name, value)` pairs, which must name each parameter exactly
    /// once with its shape (values are converted to the store's dtype).
    pub fn restore(&self, values: &[(String, Tensor)]) -> Result<()> {
        ensure!(
            values.len() == self.len(),
            "restoring {} values into a store of {} parameters",
            values.len(),
            self.len()
        );
        let mut seen = vec![false; self.len()];
        for (name, value) in values {
            let i = *self.index.get(name).ok_or_else(|| {
                invalid(format!("value `{name}` names no parameter of the store"))
            })?;
            ensure!(!seen[i], "value `{name}` given twice");
            seen[i] = true;
            let var = &self.entries[i].1;
            ensure!(
                value.dims() == var.dims(),
                "value `{name}` has shape {:?}, the parameter {:?}",
                value.dims(),
                var.dims()
            );
            let v = value
                .to_dtype(self.dtype)
                .and_then(|t| t.to_device(&self.device))
                .and_then(|t| t.contiguous())
                .and_then(|t| t.copy())
                .with_ctx(|| format!("converting `{name}`"))?;
            var.set(&v).with_ctx(|| format!("setting `{name}`"))?;
        }
        Ok(())
    }

    /// Saves every parameter to a safetensors file (atomically), with `metadata` in its header.
    pub fn save(&self, path: &Path, metadata: HashMap<String, String>) -> Result<()> {
        let tensors: Vec<(String, Tensor)> = self
            .iter()
            .map(|(n, v)| (n.to_string(), v.as_tensor().detach()))
            .collect();
        write_safetensors(path, tensors, metadata)
    }

    /// Restores every parameter from a file written by [`ParamStore::save`]; the file must hold
    /// exactly this store's names and shapes. Returns the file's metadata.
    pub fn load(&self, path: &Path) -> Result<HashMap<String, String>> {
        let file = StFile::read(path)?;
        let content = file.parse()?;
        let mut values = Vec::with_capacity(self.len());
        for (name, view) in content.tensors.tensors() {
            let t = view
                .load(&self.device)
                .map_err(|e| bad_file(path, format!("tensor `{name}`: {e}")))?;
            values.push((name, t));
        }
        self.restore(&values)
            .map_err(|e| bad_file(path, e.to_string()))?;
        Ok(content.metadata)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store() -> ParamStore {
        let mut s = ParamStore::cpu_f32();
        s.insert(
            "a.w",
            &Tensor::new(&[[1.0f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap(),
        )
        .unwrap();
        s.insert("a.b", &Tensor::new(&[0.5f32, -0.25], &Device::Cpu).unwrap())
            .unwrap();
        s
    }

    #[test]
    fn order_names_duplicates_and_shapes() {
        let mut s = store();
        assert_eq!(s.names(), vec!["a.w", "a.b"]);
        assert_eq!(s.num_elements(), 6);
        assert!(s
            .insert("a.w", &Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap())
            .is_err());
        assert!(s.require("a.b", &[3]).is_err());
        assert!(s.require("zzz", &[2]).is_err());
        assert!(s.require("a.b", &[2]).is_ok());
    }

    #[test]
    fn deep_copy_is_independent_and_copy_from_restores() {
        let s = store();
        let t = s.deep_copy().unwrap();
        s.get("a.b")
            .unwrap()
            .set(&Tensor::new(&[9.0f32, 9.0], &Device::Cpu).unwrap())
            .unwrap();
        assert_eq!(
            t.get("a.b").unwrap().to_vec1::<f32>().unwrap(),
            vec![0.5, -0.25]
        );
        t.copy_from(&s).unwrap();
        assert_eq!(
            t.get("a.b").unwrap().to_vec1::<f32>().unwrap(),
            vec![9.0, 9.0]
        );
        let mut other = ParamStore::cpu_f32();
        other
            .insert("x", &Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        assert!(t.copy_from(&other).is_err());
    }

    #[test]
    fn save_load_round_trip_is_exact_and_mismatches_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        let s = store();
        let odd = Tensor::new(&[f32::MIN_POSITIVE, 1.0e-45], &Device::Cpu).unwrap();
        s.get("a.b").unwrap().set(&odd).unwrap();
        let meta = HashMap::from([("k".to_string(), "v".to_string())]);
        s.save(&path, meta.clone()).unwrap();
        let t = store();
        t.get("a.w")
            .unwrap()
            .set(&Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        assert_eq!(t.load(&path).unwrap(), meta);
        for ((_, a), (_, b)) in s
            .snapshot()
            .unwrap()
            .iter()
            .zip(t.snapshot().unwrap().iter())
        {
            let a: Vec<u32> = a
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            let b: Vec<u32> = b
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            assert_eq!(a, b);
        }
        let mut bigger = store();
        bigger
            .insert("c", &Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        assert!(bigger.load(&path).is_err());
        assert!(store().load(&dir.path().join("missing")).is_err());
    }
}
