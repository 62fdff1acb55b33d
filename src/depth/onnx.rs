//! The ONNX Runtime backend of [`DepthEstimator`], through `ort` with the runtime loaded at
//! run time (`load-dynamic`): no binary is downloaded at build time.
//!
//! The shared library is found in this order: `ORT_DYLIB_PATH`; the project cache
//! (`EDAM_CACHE_DIR/onnxruntime/`, else `.cache/onnxruntime/` in the repository that holds the
//! running executable, where `tools/setup.sh` puts it); an installed Python `onnxruntime`
//! (`onnxruntime/capi/`). Otherwise [`DepthError::LibraryNotFound`] says what to install.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorRef, ValueType};

use super::post::{DepthPostParams, depth_from_disparity};
use super::{DepthError, DepthEstimator};
use crate::image::{DepthImage, Mask, Rgb8Image, resize_bilinear_rgb};

/// The ONNX Runtime version `tools/setup.sh` installs (the PyPI `onnxruntime` wheel).
pub const PINNED_ORT_VERSION: &str = "1.31.1";

/// Graph optimisation level, as ONNX Runtime names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum OptimizationLevel {
    /// No graph optimisation.
    Disable,
    /// Constant folding and redundancy elimination.
    Basic,
    /// Plus node fusions.
    Extended,
    /// Everything, including layout optimisations (`ORT_ENABLE_ALL`).
    #[default]
    All,
}

/// Session options of the ONNX backend.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OnnxConfig {
    /// Threads inside one operator. Default 2 (this machine class has 2 cores).
    pub intra_threads: usize,
    /// Graph optimisation level. Default `all`.
    pub optimization_level: OptimizationLevel,
    /// Post-processing; fields the model's metadata sets (scale, min/max depth) override
    /// these defaults unless `ignore_model_metadata` is set.
    pub post: DepthPostParams,
    /// Use `post` as given even where the model's metadata says otherwise.
    pub ignore_model_metadata: bool,
}

impl Default for OnnxConfig {
    fn default() -> Self {
        Self {
            intra_threads: 2,
            optimization_level: OptimizationLevel::All,
            post: DepthPostParams::default(),
            ignore_model_metadata: false,
        }
    }
}

/// The candidate library paths, in search order, with a description of each.
pub fn library_candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        out.push(PathBuf::from(p));
        // An explicit path is the user's choice: no silent fallback past it.
        return out;
    }
    let mut cache_dirs = Vec::new();
    if let Some(dir) = std::env::var_os("EDAM_CACHE_DIR") {
        cache_dirs.push(PathBuf::from(dir));
    }
    if let Ok(exe) = std::env::current_exe() {
        // target/{debug,release}/[deps/]edam -> the repository's .cache/
        for dir in exe.ancestors().skip(1).take(4) {
            if dir.join("Cargo.toml").is_file() {
                cache_dirs.push(dir.join(".cache"));
                break;
            }
        }
    }
    if let Ok(dir) = std::env::current_dir() {
        cache_dirs.push(dir.join(".cache"));
    }
    for dir in cache_dirs {
        out.push(dir.join("onnxruntime").join("libonnxruntime.so"));
    }
    for python in [".venv/bin/python", "python3"] {
        if let Some(p) = python_onnxruntime(python) {
            out.push(p);
        }
    }
    out
}

/// Asks a Python interpreter where its `onnxruntime` package keeps the shared library.
fn python_onnxruntime(python: &str) -> Option<PathBuf> {
    let out = std::process::Command::new(python)
        .args([
            "-c",
            "import onnxruntime, os, glob; d = os.path.join(os.path.dirname(onnxruntime.__file__), 'capi'); \
             print(sorted(glob.glob(os.path.join(d, 'libonnxruntime.so*')))[0])",
        ])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let path = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    path.is_file().then_some(path)
}

/// Finds the ONNX Runtime shared library.
pub fn find_library() -> Result<PathBuf, DepthError> {
    let candidates = library_candidates();
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| DepthError::LibraryNotFound {
            looked_at: candidates
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            pinned: PINNED_ORT_VERSION,
        })
}

/// The process-wide ONNX Runtime environment, loaded once from `library`.
fn environment(library: &Path) -> Result<&'static ort::environment::Environment, DepthError> {
    static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    let result = ENV.get_or_init(|| {
        let builder = ort::init_from(library).map_err(|e| e.to_string())?;
        builder.with_name("edam").build().map_err(|e| e.to_string())
    });
    result.as_ref().map_err(|message| DepthError::LibraryLoad {
        path: library.to_path_buf(),
        message: message.clone(),
    })
}

/// Metadata keys that `tools/export_onnx.py` writes.
pub mod metadata_keys {
    /// Network input height, pixels.
    pub const HEIGHT: &str = "height";
    /// Network input width, pixels.
    pub const WIDTH: &str = "width";
    /// Metres per network depth unit.
    pub const METRES_PER_UNIT: &str = "metres_per_unit";
    /// `disp_to_depth` minimum, network units.
    pub const MIN_DEPTH: &str = "min_depth";
    /// `disp_to_depth` maximum, network units.
    pub const MAX_DEPTH: &str = "max_depth";
    /// The loss it was trained with (`stereo`, `mono`, `mono+stereo`).
    pub const LOSS: &str = "loss";
}

/// A Monodepth2 / Endo-Depth network run by ONNX Runtime.
pub struct OnnxDepthEstimator {
    session: Session,
    model_path: PathBuf,
    input_name: String,
    width: u32,
    height: u32,
    post: DepthPostParams,
    loss: Option<String>,
    input: Vec<f32>,
}

impl std::fmt::Debug for OnnxDepthEstimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxDepthEstimator")
            .field("model_path", &self.model_path)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("post", &self.post)
            .finish_non_exhaustive()
    }
}

fn dims(ty: &ValueType) -> Option<Vec<i64>> {
    match ty {
        ValueType::Tensor { shape, .. } => Some(shape.iter().copied().collect()),
        _ => None,
    }
}

impl OnnxDepthEstimator {
    /// Loads a model, finding the runtime library with [`find_library`].
    pub fn open(model_path: &Path, config: &OnnxConfig) -> Result<Self, DepthError> {
        Self::open_with_library(model_path, config, &find_library()?)
    }

    /// Loads a model with the runtime library at `library`.
    pub fn open_with_library(
        model_path: &Path,
        config: &OnnxConfig,
        library: &Path,
    ) -> Result<Self, DepthError> {
        if !model_path.is_file() {
            return Err(DepthError::ModelMissing {
                path: model_path.to_path_buf(),
            });
        }
        if config.intra_threads == 0 {
            return Err(DepthError::Parameter {
                name: "intra_threads",
                value: 0.0,
                expected: ">= 1",
            });
        }
        let env = environment(library)?;
        let model_err = |message: String| DepthError::Model {
            path: model_path.to_path_buf(),
            message,
        };
        let level = match config.optimization_level {
            OptimizationLevel::Disable => GraphOptimizationLevel::Disable,
            OptimizationLevel::Basic => GraphOptimizationLevel::Level1,
            OptimizationLevel::Extended => GraphOptimizationLevel::Level2,
            // rc.15's Level3 is ORT_ENABLE_LAYOUT, which older runtimes reject; All is ENABLE_ALL.
            OptimizationLevel::All => GraphOptimizationLevel::All,
        };
        let session = Session::builder(env)
            .map_err(|e| model_err(e.to_string()))?
            .with_intra_threads(config.intra_threads)
            .map_err(|e| model_err(e.to_string()))?
            .with_optimization_level(level)
            .map_err(|e| model_err(e.to_string()))?
            .commit_from_file(model_path)
            .map_err(|e| model_err(format!("not a loadable ONNX model: {e}")))?;

        let inputs = session.inputs();
        if inputs.len() != 1 {
            return Err(DepthError::ModelShape {
                path: model_path.to_path_buf(),
                what: "inputs",
                expected: "one image input".into(),
                got: format!("{} inputs", inputs.len()),
            });
        }
        let input_name = inputs[0].name().to_string();
        let in_dims = dims(inputs[0].dtype()).unwrap_or_default();
        let metadata = session.metadata().map_err(|e| model_err(e.to_string()))?;
        let meta = |key: &str| metadata.custom(key);
        let meta_f64 = |key: &str| meta(key).and_then(|v| v.trim().parse::<f64>().ok());
        let shape_err = |what: &'static str, expected: &str, got: &[i64]| DepthError::ModelShape {
            path: model_path.to_path_buf(),
            what,
            expected: expected.into(),
            got: format!("{got:?}"),
        };
        if in_dims.len() != 4 || in_dims[1] != 3 || (in_dims[0] != 1 && in_dims[0] != -1) {
            return Err(shape_err("input", "a float tensor [1, 3, H, W]", &in_dims));
        }
        let pick = |dim: i64, key: &str| -> Option<u32> {
            if dim > 0 {
                Some(dim as u32)
            } else {
                meta_f64(key).filter(|v| *v >= 1.0).map(|v| v as u32)
            }
        };
        let (Some(height), Some(width)) = (
            pick(in_dims[2], metadata_keys::HEIGHT),
            pick(in_dims[3], metadata_keys::WIDTH),
        ) else {
            return Err(shape_err(
                "input",
                "static H and W, or 'height' and 'width' metadata",
                &in_dims,
            ));
        };
        let outputs = session.outputs();
        let out_dims = outputs
            .first()
            .and_then(|o| dims(o.dtype()))
            .unwrap_or_default();
        let out_ok = match out_dims.len() {
            4 => out_dims[1] == 1,
            3 => true,
            _ => false,
        };
        if !out_ok {
            return Err(shape_err(
                "output 0",
                "a disparity tensor [1, 1, h, w]",
                &out_dims,
            ));
        }
        let mut post = config.post;
        if !config.ignore_model_metadata {
            if let Some(v) = meta_f64(metadata_keys::METRES_PER_UNIT) {
                post.metres_per_unit = v;
            }
            if let Some(v) = meta_f64(metadata_keys::MIN_DEPTH) {
                post.min_depth_units = v;
            }
            if let Some(v) = meta_f64(metadata_keys::MAX_DEPTH) {
                post.max_depth_units = v;
            }
        }
        post.validate()?;
        let loss = meta(metadata_keys::LOSS);
        drop(metadata);
        Ok(Self {
            session,
            model_path: model_path.to_path_buf(),
            input_name,
            width,
            height,
            post,
            loss,
            input: vec![0.0; 3 * width as usize * height as usize],
        })
    }

    /// The post-processing parameters in force (after the model's metadata).
    pub fn post_params(&self) -> &DepthPostParams {
        &self.post
    }

    /// The loss the model was trained with, if its metadata says.
    pub fn loss(&self) -> Option<&str> {
        self.loss.as_deref()
    }

    /// Runs the network on an already resized planar `[0, 1]` input, returning the disparity
    /// and its `(width, height)`. Public for benchmarks that time the network alone.
    pub fn run_network(&mut self) -> Result<(Vec<f32>, u32, u32), DepthError> {
        let shape = [1i64, 3, self.height as i64, self.width as i64];
        let tensor = TensorRef::from_array_view((shape, self.input.as_slice())).map_err(|e| {
            DepthError::Model {
                path: self.model_path.clone(),
                message: e.to_string(),
            }
        })?;
        let outputs = self
            .session
            .run(ort::inputs![self.input_name.as_str() => tensor])
            .map_err(|e| DepthError::Model {
                path: self.model_path.clone(),
                message: format!("inference failed: {e}"),
            })?;
        let (shape, data) =
            outputs[0]
                .try_extract_tensor::<f32>()
                .map_err(|e| DepthError::Model {
                    path: self.model_path.clone(),
                    message: format!("output is not a float tensor: {e}"),
                })?;
        let d: Vec<i64> = shape.iter().copied().collect();
        let (h, w) = (d[d.len() - 2], d[d.len() - 1]);
        if h <= 0 || w <= 0 || (h * w) as usize != data.len() {
            return Err(DepthError::ModelShape {
                path: self.model_path.clone(),
                what: "output 0",
                expected: "one disparity map".into(),
                got: format!("{d:?}"),
            });
        }
        Ok((data.to_vec(), w as u32, h as u32))
    }

    /// Pre-processing only: resizes `color` into the network input buffer.
    pub fn prepare(&mut self, color: &Rgb8Image) -> Result<(), DepthError> {
        resize_bilinear_rgb(color, self.width, self.height, &mut self.input)?;
        Ok(())
    }
}

impl DepthEstimator for OnnxDepthEstimator {
    fn input_size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    fn estimate(
        &mut self,
        color: &Rgb8Image,
        invalid: Option<&Mask>,
        depth_m: &mut DepthImage,
    ) -> Result<(), DepthError> {
        depth_m.check_size("depth output", color.width(), color.height())?;
        self.prepare(color)?;
        let (disp, w, h) = self.run_network()?;
        depth_from_disparity(&disp, w, h, &self.post, invalid, depth_m)
    }
}
