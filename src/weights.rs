//! Weight sources: memory-mapped safetensors (single or sharded), PyTorch
//! pickles (`.pth`, `pytorch_model-*.bin`), or seeded random variables for
//! presets and training.
//!
//! Every lookup goes through [`Vb`], which names the full tensor and the file
//! it was expected in when something is missing or mis-shaped, and converts
//! the stored dtype (f32, f16, bf16) to the model's dtype at load.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::{safetensors::MmapedSafetensors, DType, Device, Shape, Tensor, Var};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_distr::Distribution;

use crate::error::{Error, Result};
use crate::model::linear::Linear;
use crate::model::packed::Kernel;

/// How a variable is initialised when the weights are random (presets, training).
#[derive(Debug, Clone, Copy)]
pub enum Init {
    /// N(0, std²).
    Normal(f64),
    /// All ones (norm gains).
    Ones,
    /// All zeros (biases).
    Zeros,
}

enum FileKind {
    Safetensors(MmapedSafetensors),
    Pth(candle_core::pickle::PthTensors),
}

struct SourceFile {
    path: PathBuf,
    kind: FileKind,
}

/// Tensors read from checkpoint files. Names in the files may be mapped onto
/// model names by a prefix (a LAVIS `.pth` holds `blocks.0…`, the model asks
/// for `model.vision_tower.blocks.0…`).
struct FileWeights {
    files: Vec<SourceFile>,
    /// model name → (file index, name inside the file)
    index: HashMap<String, (usize, String)>,
}

enum Backend {
    Files(FileWeights),
    Vars {
        map: VarMap,
        rng: Box<Mutex<rand_chacha::ChaCha8Rng>>,
        /// Linear weights drawn N(0, 1/fan_in) instead of N(0, 0.02²).
        fan_in: bool,
        /// Inference only: tensors are handed out detached (no autograd graph,
        /// the inference kernels) and [`Weights::var_map`] is `None`; on the
        /// CPU each is drawn by [`seeded_normal`] and not kept.
        frozen: bool,
        seed: u64,
    },
    /// Shapes only: every tensor is a broadcast zero (no memory), and its
    /// element count is recorded, to count a configuration's parameters.
    Meta {
        counts: Mutex<Vec<(String, usize)>>,
    },
}

/// A set of named tensors, loaded on demand in the model's dtype and device.
pub struct Weights {
    backend: Backend,
    dtype: DType,
    device: Device,
    used: Mutex<HashSet<String>>,
    progress: Option<indicatif::ProgressBar>,
    /// Linear layers are packed in bf16 for this CPU kernel as they load.
    pack: Option<Kernel>,
}

impl Weights {
    /// Empty file-backed weights; add files with [`Weights::add_safetensors`] / [`Weights::add_pth`].
    pub fn files(dtype: DType, device: &Device) -> Self {
        Self {
            backend: Backend::Files(FileWeights {
                files: Vec::new(),
                index: HashMap::new(),
            }),
            dtype,
            device: device.clone(),
            used: Mutex::new(HashSet::new()),
            progress: None,
            pack: None,
        }
    }

    /// Random weights drawn from a seeded generator; every tensor becomes a
    /// trainable [`Var`] in the returned weights' [`VarMap`].
    pub fn random(seed: u64, dtype: DType, device: &Device) -> Self {
        Self::random_init(seed, dtype, device, false)
    }

    /// Seeded random weights for inference (`--model tiny|trackvla-7b`), as
    /// plain tensors. Variables would route every op through the
    /// differentiable training path and keep every intermediate of a forward
    /// alive in its graph (GPU memory of a 7B prefill), which a served or
    /// profiled model never needs. On the CPU each tensor is drawn from its
    /// own generators (the seed and its name, [`seeded_normal`]) in parallel,
    /// the same values whatever the thread count and load order, and only
    /// the model holds it: the 7B preset is made in its own size (≈ 1 min on
    /// 2 cores).
    pub fn random_frozen(seed: u64, dtype: DType, device: &Device) -> Self {
        let mut w = Self::random_init(seed, dtype, device, false);
        if let Backend::Vars { frozen, .. } = &mut w.backend {
            *frozen = true;
        }
        w
    }

    /// Like [`Weights::random`]; with `fan_in`, linear weights are drawn
    /// N(0, 1/fan_in) (unit-variance activations), the start training needs
    /// at small widths: with 0.02 every attention logit of a 128-wide model
    /// starts near zero and attention stays uniform for hundreds of steps.
    pub fn random_init(seed: u64, dtype: DType, device: &Device, fan_in: bool) -> Self {
        if !device.is_cpu() {
            // Seeds the device generator that draws GPU weights (see `load`).
            if let Err(e) = device.set_seed(seed) {
                tracing::warn!(error = %e, "cannot seed the device's generator");
            }
        }
        Self {
            backend: Backend::Vars {
                map: VarMap::new(),
                rng: Box::new(Mutex::new(rand_chacha::ChaCha8Rng::seed_from_u64(seed))),
                fan_in,
                frozen: false,
                seed,
            },
            dtype,
            device: device.clone(),
            used: Mutex::new(HashSet::new()),
            progress: None,
            pack: None,
        }
    }

    /// Linear layers of these weights are packed in bf16 for `kernel` as the
    /// model loads them ([`crate::model::linear::Linear::packed`]); the other
    /// tensors stay in the weights' dtype. Ignored off the CPU.
    pub fn with_packing(mut self, kernel: Option<Kernel>) -> Self {
        self.pack = kernel.filter(|_| self.device.is_cpu());
        self
    }

    /// The kernel linear layers are packed for ([`Weights::with_packing`]).
    pub fn packing(&self) -> Option<Kernel> {
        self.pack
    }

    /// Weights that allocate nothing, for counting parameters of a config.
    pub fn meta() -> Self {
        Self {
            backend: Backend::Meta {
                counts: Mutex::new(Vec::new()),
            },
            dtype: DType::F32,
            device: Device::Cpu,
            used: Mutex::new(HashSet::new()),
            progress: None,
            pack: None,
        }
    }

    /// Parameters requested so far, by tensor name (meta weights only).
    pub fn counts(&self) -> Vec<(String, usize)> {
        match &self.backend {
            Backend::Meta { counts } => counts.lock().map(|c| c.clone()).unwrap_or_default(),
            _ => Vec::new(),
        }
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The variables of random weights (None for file-backed weights).
    pub fn var_map(&self) -> Option<&VarMap> {
        match &self.backend {
            Backend::Vars { frozen: true, .. } => None,
            Backend::Vars { map, .. } => Some(map),
            _ => None,
        }
    }

    /// Memory-maps one safetensors file; its tensor `n` becomes model tensor `prefix + n`.
    pub fn add_safetensors(&mut self, path: &Path, prefix: &str) -> Result<()> {
        // SAFETY: the file is mapped read-only; checkpoints are not modified while served.
        let st = unsafe { MmapedSafetensors::new(path) }.map_err(|e| Error::Weights {
            file: path.display().to_string(),
            message: e.to_string(),
        })?;
        let names: Vec<String> = st.tensors().into_iter().map(|(n, _)| n).collect();
        self.add_file(path, FileKind::Safetensors(st), names, prefix)
    }

    /// Reads the tensor table of a PyTorch pickle (`.pth`/`.bin`, zip format);
    /// `key` selects a nested state dict (e.g. "model"), if any.
    pub fn add_pth(&mut self, path: &Path, key: Option<&str>, prefix: &str) -> Result<()> {
        let pth = candle_core::pickle::PthTensors::new(path, key).map_err(|e| Error::Weights {
            file: path.display().to_string(),
            message: e.to_string(),
        })?;
        let names: Vec<String> = pth.tensor_infos().keys().cloned().collect();
        self.add_file(path, FileKind::Pth(pth), names, prefix)
    }

    fn add_file(
        &mut self,
        path: &Path,
        kind: FileKind,
        names: Vec<String>,
        prefix: &str,
    ) -> Result<()> {
        let Backend::Files(fw) = &mut self.backend else {
            return Err(Error::Invalid(
                "cannot add files to random weights".to_string(),
            ));
        };
        let idx = fw.files.len();
        fw.files.push(SourceFile {
            path: path.to_path_buf(),
            kind,
        });
        for n in names {
            fw.index.insert(format!("{prefix}{n}"), (idx, n));
        }
        Ok(())
    }

    /// Makes every tensor named `from…` also available as `to…` (files only;
    /// existing names win).
    pub fn alias_prefix(&mut self, from: &str, to: &str) {
        if let Backend::Files(fw) = &mut self.backend {
            let extra: Vec<(String, (usize, String))> = fw
                .index
                .iter()
                .filter_map(|(k, v)| {
                    k.strip_prefix(from)
                        .map(|rest| (format!("{to}{rest}"), v.clone()))
                })
                .collect();
            for (k, v) in extra {
                fw.index.entry(k).or_insert(v);
            }
        }
    }

    /// Number of tensors in the files (0 for random weights).
    pub fn len(&self) -> usize {
        match &self.backend {
            Backend::Files(fw) => fw.index.len(),
            _ => 0,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Total size of the weight files in bytes.
    pub fn file_bytes(&self) -> u64 {
        match &self.backend {
            Backend::Files(fw) => fw
                .files
                .iter()
                .filter_map(|f| std::fs::metadata(&f.path).ok())
                .map(|m| m.len())
                .sum(),
            _ => 0,
        }
    }

    /// Ticks `bar` once per tensor loaded (for multi-GB checkpoints).
    pub fn set_progress(&mut self, bar: indicatif::ProgressBar) {
        self.progress = Some(bar);
    }

    /// Finishes the progress bar, if any.
    pub fn finish_progress(&self) {
        if let Some(p) = &self.progress {
            p.finish_and_clear();
        }
    }

    /// Whether a model tensor exists (always true for random weights).
    pub fn contains(&self, name: &str) -> bool {
        match &self.backend {
            Backend::Files(fw) => fw.index.contains_key(name),
            Backend::Vars { .. } | Backend::Meta { .. } => true,
        }
    }

    /// Model tensor names present in the files that no stage asked for.
    pub fn unused(&self) -> Vec<String> {
        let used = self.used.lock().map(|u| u.clone()).unwrap_or_default();
        match &self.backend {
            Backend::Files(fw) => {
                let mut v: Vec<String> = fw
                    .index
                    .keys()
                    .filter(|k| !used.contains(*k))
                    .cloned()
                    .collect();
                v.sort();
                v
            }
            Backend::Vars { .. } | Backend::Meta { .. } => Vec::new(),
        }
    }

    /// A description of where tensors are read from, for error messages.
    fn origin(&self) -> String {
        match &self.backend {
            Backend::Files(fw) => {
                let files: Vec<String> = fw
                    .files
                    .iter()
                    .map(|f| f.path.display().to_string())
                    .collect();
                if files.is_empty() {
                    "(no weight files)".to_string()
                } else {
                    files.join(", ")
                }
            }
            Backend::Vars { .. } => "(random weights)".to_string(),
            Backend::Meta { .. } => "(shapes only)".to_string(),
        }
    }

    fn load(&self, name: &str, shape: &Shape, init: Init) -> Result<Tensor> {
        if let Ok(mut u) = self.used.lock() {
            u.insert(name.to_string());
        }
        if let Some(p) = &self.progress {
            p.inc(1);
        }
        match &self.backend {
            Backend::Files(fw) => {
                let Some((idx, inner)) = fw.index.get(name) else {
                    return Err(Error::MissingTensor {
                        name: name.to_string(),
                        file: self.origin(),
                    });
                };
                let file = &fw.files[*idx];
                let werr = |e: candle_core::Error| Error::Weights {
                    file: file.path.display().to_string(),
                    message: format!("tensor `{name}`: {e}"),
                };
                let t = match &file.kind {
                    FileKind::Safetensors(st) => st.load(inner, &self.device).map_err(werr)?,
                    FileKind::Pth(p) => {
                        p.get(inner)
                            .map_err(werr)?
                            .ok_or_else(|| Error::MissingTensor {
                                name: name.to_string(),
                                file: file.path.display().to_string(),
                            })?
                    }
                };
                if t.shape() != shape {
                    return Err(Error::TensorShape {
                        name: name.to_string(),
                        file: file.path.display().to_string(),
                        expected: shape.dims().to_vec(),
                        actual: t.dims().to_vec(),
                    });
                }
                Ok(t.to_dtype(self.dtype)?.to_device(&self.device)?)
            }
            Backend::Meta { counts } => {
                if let Ok(mut c) = counts.lock() {
                    c.push((name.to_string(), shape.elem_count()));
                }
                Ok(Tensor::zeros(1, self.dtype, &self.device)?
                    .reshape(vec![1; shape.rank()])?
                    .broadcast_as(shape.clone())?)
            }
            Backend::Vars {
                map,
                rng,
                frozen,
                seed,
                ..
            } => {
                if *frozen && self.device.is_cpu() {
                    let n = shape.elem_count();
                    let values = match init {
                        Init::Ones => vec![1.0; n],
                        Init::Zeros => vec![0.0; n],
                        Init::Normal(std) => seeded_normal(*seed, name, n, std as f32)?,
                    };
                    return Ok(Tensor::from_vec(values, shape.clone(), &self.device)?
                        .to_dtype(self.dtype)?);
                }
                let hand_out = |t: Tensor| if *frozen { t.detach() } else { t };
                let data = map.data();
                let mut data = data
                    .lock()
                    .map_err(|_| Error::Invalid("variable map poisoned".to_string()))?;
                if let Some(v) = data.get(name) {
                    if v.shape() != shape {
                        return Err(Error::TensorShape {
                            name: name.to_string(),
                            file: self.origin(),
                            expected: shape.dims().to_vec(),
                            actual: v.dims().to_vec(),
                        });
                    }
                    return Ok(hand_out(v.as_tensor().clone()));
                }
                let n = shape.elem_count();
                if let (Init::Normal(std), false) = (init, self.device.is_cpu()) {
                    // On a GPU the device's seeded generator draws the values
                    // (cuRAND: the 7B preset in seconds instead of minutes of
                    // ChaCha on one core); they differ from the CPU's.
                    let t = Tensor::randn(0f32, std as f32, shape.clone(), &self.device)?
                        .to_dtype(self.dtype)?;
                    let var = Var::from_tensor(&t)?;
                    let t = var.as_tensor().clone();
                    data.insert(name.to_string(), var);
                    return Ok(hand_out(t));
                }
                let values: Vec<f32> = match init {
                    Init::Ones => vec![1.0; n],
                    Init::Zeros => vec![0.0; n],
                    Init::Normal(std) => {
                        let mut rng = rng
                            .lock()
                            .map_err(|_| Error::Invalid("rng poisoned".to_string()))?;
                        let normal = rand_distr::Normal::new(0.0f32, std as f32)
                            .map_err(|e| Error::Invalid(e.to_string()))?;
                        (0..n).map(|_| normal.sample(&mut *rng)).collect()
                    }
                };
                let t =
                    Tensor::from_vec(values, shape.clone(), &self.device)?.to_dtype(self.dtype)?;
                let var = Var::from_tensor(&t)?;
                let t = var.as_tensor().clone();
                data.insert(name.to_string(), var);
                Ok(hand_out(t))
            }
        }
    }

    /// Root accessor for the model's tensor names.
    pub fn root(&self) -> Vb<'_> {
        Vb {
            weights: self,
            prefix: String::new(),
        }
    }
}

/// `n` values N(0, std²) for the tensor `name` of a preset seeded `seed`:
/// chunks of 64 Ki values, chunk `i` from ChaCha8 stream `i` of a key mixed
/// from the seed and the name (FNV-1a), drawn in parallel.
pub fn seeded_normal(seed: u64, name: &str, n: usize, std: f32) -> Result<Vec<f32>> {
    use rand_chacha::rand_core::SeedableRng as _;
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 16;
    let normal = rand_distr::Normal::new(0.0f32, std).map_err(|e| Error::Invalid(e.to_string()))?;
    let key = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    }) ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut v = vec![0f32; n];
    v.par_chunks_mut(CHUNK).enumerate().for_each(|(i, c)| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(key);
        rng.set_stream(i as u64);
        for x in c.iter_mut() {
            *x = normal.sample(&mut rng);
        }
    });
    Ok(v)
}

/// A view of [`Weights`] under a name prefix, as the model's modules see them.
#[derive(Clone)]
pub struct Vb<'a> {
    weights: &'a Weights,
    prefix: String,
}

impl<'a> Vb<'a> {
    /// The view one level down: `pp("blocks").pp(3)` → `blocks.3.`.
    pub fn pp<S: std::fmt::Display>(&self, s: S) -> Vb<'a> {
        Vb {
            weights: self.weights,
            prefix: format!("{}{}.", self.prefix, s),
        }
    }

    fn full(&self, name: &str) -> String {
        format!("{}{}", self.prefix, name)
    }

    /// Loads `name` with the given shape; random weights use N(0, 0.02²).
    pub fn get<S: Into<Shape>>(&self, shape: S, name: &str) -> Result<Tensor> {
        self.get_init(shape, name, Init::Normal(0.02))
    }

    /// Loads `name` with the given shape; `init` applies only to random weights.
    pub fn get_init<S: Into<Shape>>(&self, shape: S, name: &str, init: Init) -> Result<Tensor> {
        self.weights.load(&self.full(name), &shape.into(), init)
    }

    pub fn contains(&self, name: &str) -> bool {
        self.weights.contains(&self.full(name))
    }

    pub fn dtype(&self) -> DType {
        self.weights.dtype
    }
    pub fn device(&self) -> &Device {
        &self.weights.device
    }

    /// `Linear(in → out)` with weight `(out, in)` and an optional bias `(out)`.
    pub fn linear(&self, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
        let std = match &self.weights.backend {
            Backend::Vars { fan_in: true, .. } => 1.0 / (in_dim.max(1) as f64).sqrt(),
            _ => 0.02,
        };
        let w = self.get_init((out_dim, in_dim), "weight", Init::Normal(std))?;
        let b = if bias {
            Some(self.get_init(out_dim, "bias", Init::Zeros)?)
        } else {
            None
        };
        self.make_linear(w, b)
    }

    /// A linear layer over given tensors, packed when the weights pack.
    pub fn make_linear(&self, w: Tensor, b: Option<Tensor>) -> Result<Linear> {
        match self.weights.pack {
            Some(kernel) if w.device().is_cpu() => Linear::packed(&w, b.as_ref(), kernel),
            _ => Ok(Linear::dense(w, b)),
        }
    }
}

impl Weights {
    /// Stored shape of a model tensor, without loading it (files only).
    pub fn shape_of(&self, name: &str) -> Option<Vec<usize>> {
        let Backend::Files(fw) = &self.backend else {
            return None;
        };
        let (idx, inner) = fw.index.get(name)?;
        match &fw.files[*idx].kind {
            FileKind::Safetensors(st) => st.get(inner).ok().map(|v| v.shape().to_vec()),
            FileKind::Pth(p) => p
                .tensor_infos()
                .get(inner)
                .map(|i| i.layout.shape().dims().to_vec()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn draw(threads: usize, seed: u64, name: &str, n: usize) -> Vec<f32> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        pool.install(|| seeded_normal(seed, name, n, 0.02).expect("draw"))
    }

    #[test]
    fn seeded_weights_depend_on_seed_and_name_not_on_threads() {
        // Past several 64 Ki chunks, and not a multiple of one.
        let n = 5 * (1 << 16) + 123;
        let one = draw(1, 7, "model.layers.0.mlp.up_proj.weight", n);
        assert_eq!(one, draw(2, 7, "model.layers.0.mlp.up_proj.weight", n));
        assert_eq!(one, draw(3, 7, "model.layers.0.mlp.up_proj.weight", n));
        // A prefix of a longer draw: chunk i is the same stream whatever n.
        assert_eq!(
            one[..1000],
            draw(2, 7, "model.layers.0.mlp.up_proj.weight", 1000)[..]
        );
        assert_ne!(one, draw(2, 8, "model.layers.0.mlp.up_proj.weight", n));
        assert_ne!(one, draw(2, 7, "model.layers.1.mlp.up_proj.weight", n));
        // Chunks are distinct streams, not copies of the first.
        assert_ne!(one[..1000], one[1 << 16..(1 << 16) + 1000]);
        let mean = one.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let var = one.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 1e-3, "mean {mean}");
        assert!((var.sqrt() - 0.02).abs() < 1e-3, "std {}", var.sqrt());
        assert!(seeded_normal(1, "x", 4, f32::NAN).is_err());
    }
}
