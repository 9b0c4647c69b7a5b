//! Loading a Kreisel network file into tract, checked against the `kreisel-models` contract.
//!
//! The file's `kreisel.*` metadata is read first (kind, classes, input normalisation); then its
//! tensors are checked by name — one input `image`, one output `logits` for a segmentation
//! net — and the input shape is fixed to `1 × 3 × height × width` from `kreisel.input` before
//! tract optimises the graph (a symbolic batch dimension doubles tract's latency). The
//! optimised graph's output must be `1 × classes × height × width`. Every error names the file
//! and the key or tensor at fault.
//!
//! Where the file names its logits before their last bilinear scaling (`kreisel.coarse_logits`),
//! the graph is cut there: the runtime scales to the camera frame itself, deciding only class
//! boundaries from interpolated logits ([`crate::labels`]), instead of tract scaling every
//! class map to the net's input size first (a third of tract's time on the default net).

use crate::error::{Result, RuntimeError};
use kreisel_models::onnx::{NetKind, NetMetadata, INPUT_NAME, SEG_OUTPUT_NAME};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tract_onnx::prelude::*;

/// A segmentation network, optimised and ready to run.
#[derive(Debug, Clone)]
pub struct SegNet {
    path: PathBuf,
    meta: NetMetadata,
    plan: Arc<TypedRunnableModel>,
    /// Width and height of the logits the plan gives (the input's, or the coarse tensor's).
    logits_size: (u32, u32),
}

/// The `metadata_props` of an ONNX model as tract read them (`kreisel.kind`, …).
pub(crate) fn props_of(model: &InferenceModel) -> BTreeMap<String, String> {
    model
        .properties
        .iter()
        .filter_map(|(k, v)| {
            let key = k.strip_prefix("onnx.metadata_props.")?;
            let value = v
                .try_as_plain_ram()
                .ok()?
                .to_scalar::<String>()
                .ok()?
                .clone();
            Some((key.to_string(), value))
        })
        .collect()
}

/// Every `metadata_props` entry of the ONNX `bytes` (for a file called `path`), key → value.
pub fn metadata_props(path: &Path, bytes: &[u8]) -> Result<BTreeMap<String, String>> {
    Ok(props_of(&parse(path, bytes)?))
}

/// Reads the `kreisel.*` metadata of the ONNX `bytes` (for a file called `path`).
pub fn read_metadata(path: &Path, bytes: &[u8]) -> Result<NetMetadata> {
    Ok(NetMetadata::from_props(
        &path.display().to_string(),
        &metadata_props(path, bytes)?,
    )?)
}

/// Parses `bytes` and reads the contract's metadata, refusing a file of another `kind`; `path`
/// names it in errors.
pub(crate) fn parse_kind(
    path: &Path,
    bytes: &[u8],
    kind: NetKind,
) -> Result<(InferenceModel, NetMetadata)> {
    let model = parse(path, bytes)?;
    let file = path.display().to_string();
    let meta = NetMetadata::from_props(&file, &props_of(&model))?;
    if meta.kind != kind {
        return Err(kreisel_models::onnx::MetadataError {
            file,
            key: kreisel_models::onnx::KEY_KIND.into(),
            reason: format!("`{}`: expected `{}`", meta.kind.as_str(), kind.as_str()),
        }
        .into());
    }
    Ok((model, meta))
}

pub(crate) fn parse(path: &Path, bytes: &[u8]) -> Result<InferenceModel> {
    tract_onnx::onnx()
        .model_for_read(&mut std::io::Cursor::new(bytes))
        .map_err(|e| RuntimeError::bad_file(path, format!("not a readable ONNX model: {e:#}")))
}

/// Checks that `model` has the one input [`INPUT_NAME`] and the one output `output`; the error
/// names the file and what it has (`what`: "a pose net", …; `why` is added to the output's).
pub(crate) fn check_tensor_names(
    model: &InferenceModel,
    path: &Path,
    what: &str,
    output: &str,
    why: &str,
) -> Result<()> {
    let bad = |reason: String| RuntimeError::bad_file(path, reason);
    let inputs = model.input_outlets().map_err(|e| bad(format!("{e:#}")))?;
    let input_names: Vec<&str> = inputs
        .iter()
        .map(|o| model.node(o.node).name.as_str())
        .collect();
    if input_names != [INPUT_NAME] {
        return Err(bad(format!(
            "inputs {input_names:?}: {what} has one input `{INPUT_NAME}`"
        )));
    }
    let outputs = model.output_outlets().map_err(|e| bad(format!("{e:#}")))?;
    let output_names: Vec<&str> = outputs
        .iter()
        .map(|o| {
            model
                .outlet_label(*o)
                .unwrap_or(model.node(o.node).name.as_str())
        })
        .collect();
    if output_names != [output] {
        return Err(bad(format!(
            "outputs {output_names:?}: {what} has one output `{output}`{why}"
        )));
    }
    Ok(())
}

impl SegNet {
    /// Loads and checks the segmentation net `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| RuntimeError::file("read", path, e))?;
        Self::from_bytes(path, &bytes)
    }

    /// Loads and checks a segmentation net from its bytes; `path` names it in errors.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let (model, meta) = parse_kind(path, bytes, NetKind::Segmentation)?;
        let file = path.display().to_string();
        let bad = |reason: String| RuntimeError::bad_file(path, reason);
        check_tensor_names(
            &model,
            path,
            "a segmentation net",
            SEG_OUTPUT_NAME,
            " (logits; no softmax or argmax in the graph)",
        )?;
        let (w, h) = (meta.input.width as usize, meta.input.height as usize);
        let mut model = model;
        if let Some(name) = &meta.coarse_logits {
            let outlet = model.find_outlet_label(name).ok_or_else(|| {
                kreisel_models::onnx::MetadataError {
                    file: file.clone(),
                    key: kreisel_models::onnx::KEY_COARSE_LOGITS.into(),
                    reason: format!("names tensor `{name}`, which the graph does not have"),
                }
            })?;
            model
                .select_output_outlets(&[outlet])
                .map_err(|e| bad(format!("{e:#}")))?;
        }
        let fact = InferenceFact::dt_shape(f32::datum_type(), tvec!(1, 3, h, w));
        let typed = model
            .with_input_fact(0, fact)
            .and_then(|m| m.into_optimized())
            .map_err(|e| {
                bad(format!(
                    "tract cannot run it with input `{INPUT_NAME}` 1×3×{h}×{w} (from \
                     `kreisel.input`): {e:#}"
                ))
            })?;
        let classes = meta.classes.len();
        let out_shape = typed
            .output_fact(0)
            .ok()
            .and_then(|f| f.shape.as_concrete().map(<[usize]>::to_vec));
        let logits_size = match (out_shape.as_deref(), &meta.coarse_logits) {
            (Some(&[1, c, oh, ow]), None) if c == classes && (oh, ow) == (h, w) => (ow, oh),
            (Some(&[1, c, oh, ow]), Some(_))
                if c == classes && (1..=h).contains(&oh) && (1..=w).contains(&ow) =>
            {
                (ow, oh)
            }
            (shape, coarse) => {
                let (tensor, want) = match coarse {
                    Some(t) => (t.as_str(), format!("[1, {classes}, ≤ {h}, ≤ {w}]")),
                    None => (SEG_OUTPUT_NAME, format!("[1, {classes}, {h}, {w}]")),
                };
                return Err(bad(format!(
                    "tensor `{tensor}` has shape {shape:?}, expected {want} (`kreisel.classes` \
                     has {classes} entries)"
                )));
            }
        };
        let plan = typed.into_runnable().map_err(|e| bad(format!("{e:#}")))?;
        Ok(SegNet {
            path: path.to_path_buf(),
            meta,
            plan,
            logits_size: (logits_size.0 as u32, logits_size.1 as u32),
        })
    }

    /// The file it came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Its `kreisel.*` metadata.
    pub fn metadata(&self) -> &NetMetadata {
        &self.meta
    }

    /// Width and height of the logits a run gives: the input's, or those of the coarse tensor
    /// the graph was cut at.
    pub fn logits_size(&self) -> (u32, u32) {
        self.logits_size
    }

    /// Class names, index = class id, `background` at 0.
    pub fn classes(&self) -> &[String] {
        &self.meta.classes
    }

    /// A running state of the plan: holds tract's per-run buffers between frames. One per
    /// thread; the plan itself is shared.
    pub fn session(&self) -> Result<SegSession> {
        let state = self.plan.spawn().map_err(|e| self.inference_error(e))?;
        let (w, h) = (
            self.meta.input.width as usize,
            self.meta.input.height as usize,
        );
        let input =
            Arc::new(Tensor::zero::<f32>(&[1, 3, h, w]).map_err(|e| self.inference_error(e))?);
        Ok(SegSession {
            path: self.path.clone(),
            state,
            input,
            classes: self.meta.classes.len(),
            pixels: (self.logits_size.0 * self.logits_size.1) as usize,
        })
    }

    fn inference_error(&self, e: TractError) -> RuntimeError {
        RuntimeError::Inference {
            path: self.path.clone(),
            reason: format!("{e:#}"),
        }
    }
}

/// One thread's way of running a [`SegNet`]: the input tensor and tract's state, reused per
/// frame.
#[derive(Debug)]
pub struct SegSession {
    path: PathBuf,
    state: TypedSimpleState,
    input: Arc<Tensor>,
    classes: usize,
    pixels: usize,
}

impl SegSession {
    /// Fills the input tensor (`3 × height × width` values, channel-major) in place.
    pub fn fill_input<T>(&mut self, fill: impl FnOnce(&mut [f32]) -> T) -> Result<T> {
        // tract hands the input back after a run; should it still hold it, the tensor is
        // copied once.
        let t = Arc::make_mut(&mut self.input);
        let mut view = t
            .try_as_plain_ram_mut()
            .map_err(|e| RuntimeError::Inference {
                path: self.path.clone(),
                reason: format!("{e:#}"),
            })?;
        let values = view
            .as_slice_mut::<f32>()
            .map_err(|e| RuntimeError::Inference {
                path: self.path.clone(),
                reason: format!("{e:#}"),
            })?;
        Ok(fill(values))
    }

    /// Runs the net on the current input and hands its logits (`classes × height × width`)
    /// to `read`.
    pub fn run<T>(&mut self, read: impl FnOnce(&[f32]) -> T) -> Result<T> {
        let err = |reason: String| RuntimeError::Inference {
            path: self.path.clone(),
            reason,
        };
        let out = self
            .state
            .run(tvec!(TValue::from_const(self.input.clone())))
            .map_err(|e| err(format!("{e:#}")))?;
        let logits = out
            .first()
            .ok_or_else(|| err("no output".into()))?
            .try_as_plain_ram()
            .map_err(|e| err(format!("{e:#}")))?
            .as_slice::<f32>()
            .map_err(|e| err(format!("{e:#}")))?;
        if logits.len() != self.classes * self.pixels {
            return Err(err(format!(
                "{} logits, expected {} classes × {} pixels",
                logits.len(),
                self.classes,
                self.pixels
            )));
        }
        Ok(read(logits))
    }
}
