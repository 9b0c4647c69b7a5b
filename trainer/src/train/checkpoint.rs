//! Checkpoints of a training run: the weights as safetensors (burn's store, readable by any
//! safetensors reader), the Adam state (burn's burnpack bytes) and a JSON state naming them.
//!
//! ```text
//! NETS_DIR/checkpoint/
//!   state.json                 what was done: epoch, batch within it, steps, seconds, the curve,
//!                              and which files below hold it (written last, atomically)
//!   model_SSSSSSSS.safetensors the weights after step S (names as burn's module paths)
//!   optimizer_SSSSSSSS.bpk     the optimizer's state after step S
//! ```
//!
//! The weights and optimizer files of a step are written (atomically) before the state that
//! names them, and older ones removed after it, so a kill at any point leaves a consistent
//! checkpoint. Optimizer state is keyed by parameter id, and safetensors carries no ids: every
//! parameter's id is therefore derived from its module path ([`ids_from_paths`]), the same in
//! every run of the same architecture.

use crate::error::{Result, TrainError};
use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Tensor;
use kreisel_hal::fsutil::write_atomic;
use std::path::Path;

/// Gives every parameter of `module` an id derived from its path (FNV-1a of the dotted path).
pub fn ids_from_paths<M: Module>(module: M) -> M {
    struct Ids {
        path: Vec<String>,
    }
    impl Ids {
        fn id(&self) -> ParamId {
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for b in self.path.join(".").bytes() {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
            ParamId::from(h)
        }
    }
    impl ModuleMapper for Ids {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let mut param = param;
            param.id = self.id();
            param
        }
    }
    module.map(&mut Ids { path: Vec::new() })
}

/// The weights of `module` as safetensors bytes.
pub fn weights_bytes<M: Module>(module: &M) -> Result<Vec<u8>> {
    let mut store = SafetensorsStore::from_bytes(None);
    module
        .save_into(&mut store)
        .map_err(|e| TrainError::invalid("weights", format!("cannot serialise: {e}")))?;
    store
        .get_bytes()
        .map_err(|e| TrainError::invalid("weights", format!("cannot serialise: {e}")))
}

/// Writes the weights of `module` to `path` atomically.
pub fn save_weights<M: Module>(module: &M, path: &Path) -> Result<()> {
    write_atomic(path, &weights_bytes(module)?)?;
    Ok(())
}

/// Loads every weight of `module` from the safetensors file `path`; a missing tensor or a
/// shape that differs is an error naming the file.
pub fn load_weights<M: Module>(module: &mut M, path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::file("read", path, e))?;
    load_weights_bytes(module, bytes, path)
}

/// [`load_weights`] from safetensors bytes; errors name `path` (where they came from).
pub fn load_weights_bytes<M: Module>(module: &mut M, bytes: Vec<u8>, path: &Path) -> Result<()> {
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(false);
    let applied = module
        .load_from(&mut store)
        .map_err(|e| TrainError::bad_file(path, format!("not weights of this net: {e}")))?;
    if !applied.errors.is_empty() || !applied.missing.is_empty() {
        return Err(TrainError::bad_file(
            path,
            format!(
                "not weights of this net: {} missing, {} do not fit{}",
                applied.missing.len(),
                applied.errors.len(),
                applied
                    .errors
                    .first()
                    .map(|e| format!(" (first: {e:?})"))
                    .unwrap_or_default()
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::rcu::Rcu;
    use burn::tensor::Device;

    #[test]
    fn ids_depend_only_on_paths_and_weights_round_trip() {
        let device = Device::flex();
        let a = ids_from_paths(Rcu::new(3, &device));
        let b = ids_from_paths(Rcu::new(3, &device));
        assert_eq!(a.conv1.weight.id, b.conv1.weight.id);
        assert_ne!(a.conv1.weight.id, a.conv2.weight.id);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.safetensors");
        save_weights(&a, &p).unwrap();
        let mut c = ids_from_paths(Rcu::new(3, &device));
        load_weights(&mut c, &p).unwrap();
        let va = crate::nets::layers::values(a.conv1.weight.val(), "a").unwrap();
        let vc = crate::nets::layers::values(c.conv1.weight.val(), "c").unwrap();
        assert_eq!(va, vc);
        assert_eq!(c.conv1.weight.id, a.conv1.weight.id);
        // Another width does not load, and the error names the file.
        let mut d = Rcu::new(4, &device);
        let e = load_weights(&mut d, &p).unwrap_err().to_string();
        assert!(e.contains("w.safetensors"), "{e}");
    }
}
