//! LLaMA / Vicuna decoder (paper §3 "LLM", HF `LlamaModel` math), trimmed from
//! the structure of candle-transformers' `llama.rs` so that it takes input
//! embeddings, returns the final hidden states (after the last RMSNorm), and
//! keeps an explicit per-request KV cache.

use candle_core::quantized::{GgmlDType, QMatMul, QStorage, QTensor};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::Embedding;

use super::linear::Linear;

use crate::model::fused;
use crate::model::ops::{self, RmsNorm};

use crate::config::LlmConfig;
use crate::error::{Error, Result};
use crate::weights::{Init, Vb};

/// Rotary tables for positions `0..max_position_embeddings`, `(P, head_dim/2)`.
struct Rotary {
    cos: Tensor,
    sin: Tensor,
    /// llama.cpp's layout (GGUF): Q/K rows permuted so rotated pairs are adjacent.
    interleaved: bool,
}

impl Rotary {
    fn new(cfg: &LlmConfig, dtype: DType, device: &Device) -> Result<Self> {
        let hd = cfg.head_dim();
        let inv: Vec<f32> = (0..hd)
            .step_by(2)
            .map(|i| 1.0 / (cfg.rope_theta.powf(i as f64 / hd as f64) as f32))
            .collect();
        let n = inv.len();
        let inv = Tensor::from_vec(inv, (1, n), device)?;
        let pos = Tensor::arange(0u32, cfg.max_position_embeddings as u32, device)?
            .to_dtype(DType::F32)?
            .reshape((cfg.max_position_embeddings, 1))?;
        let freqs = pos.matmul(&inv)?;
        Ok(Self {
            cos: freqs.cos()?.to_dtype(dtype)?,
            sin: freqs.sin()?.to_dtype(dtype)?,
            interleaved: false,
        })
    }

    /// `(B, H, L, hd)` at positions `pos..pos+L`, HF's rotate-half convention.
    fn apply(&self, x: &Tensor, pos: usize) -> Result<Tensor> {
        let l = x.dim(2)?;
        let cos = self.cos.narrow(0, pos, l)?;
        let sin = self.sin.narrow(0, pos, l)?;
        if self.interleaved {
            ops::rope_i(x, &cos, &sin)
        } else {
            ops::rope(x, &cos, &sin)
        }
    }
}

/// Keys and values of the positions seen so far, one entry per layer, each
/// `(B, KV, T, hd)` in f32 whatever the compute dtype (the attention scores
/// and softmax run in f32; storing them so converts each position once).
#[derive(Clone, Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor, Tensor)>>,
}

impl KvCache {
    /// Number of cached positions.
    pub fn len(&self) -> usize {
        self.layers
            .first()
            .and_then(|l| l.as_ref())
            .and_then(|(k, _)| k.dim(2).ok())
            .unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A bias-free projection, dense or quantized (Q8_0 / Q4K, CPU kernels run
/// near memory bandwidth).
enum Proj {
    Dense(Linear),
    Quant(QMatMul),
}

impl Proj {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Proj::Dense(l) => Ok(l.forward(x)?),
            Proj::Quant(q) => {
                let dt = x.dtype();
                Ok(q.forward(&x.to_dtype(DType::F32)?)?.to_dtype(dt)?)
            }
        }
    }

    /// Quantizes a dense projection in place; widths the block size does not
    /// divide fall back to Q8_0 (block 32), then stay dense. Returns the kind used.
    fn quantize(&mut self, kind: GgmlDType) -> Result<Option<GgmlDType>> {
        let Proj::Dense(l) = self else {
            return Ok(None);
        };
        // Quantized on the host: candle's CUDA quantizer copies the f32 weight
        // to the host and quantizes there anyway. Copying the stored
        // (bf16/f16) weight instead halves that transfer and needs no f32
        // copy in GPU memory; the blocks then go to the device in one upload.
        let device = l.device();
        let w = l.weight_f32()?;
        let in_dim = w.dim(1)?;
        let kind = if in_dim.is_multiple_of(kind.block_size()) {
            kind
        } else if in_dim.is_multiple_of(GgmlDType::Q8_0.block_size()) {
            GgmlDType::Q8_0
        } else {
            return Ok(None);
        };
        let q = QTensor::quantize(&w, kind)?;
        let q = match device {
            Device::Cpu => q,
            _ => QTensor::new(
                QStorage::from_data(q.data()?, &device, kind)?,
                q.shape().clone(),
            )?,
        };
        *self = Proj::Quant(QMatMul::from_qtensor(q)?);
        Ok(Some(kind))
    }
}

struct Attention {
    q_proj: Proj,
    k_proj: Proj,
    v_proj: Proj,
    o_proj: Proj,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn load(vb: Vb, cfg: &LlmConfig) -> Result<Self> {
        let d = cfg.hidden_size;
        let hd = cfg.head_dim();
        let kv = cfg.num_kv_heads() * hd;
        Ok(Self {
            q_proj: Proj::Dense(
                vb.pp("q_proj")
                    .linear(d, cfg.num_attention_heads * hd, false)?,
            ),
            k_proj: Proj::Dense(vb.pp("k_proj").linear(d, kv, false)?),
            v_proj: Proj::Dense(vb.pp("v_proj").linear(d, kv, false)?),
            o_proj: Proj::Dense(
                vb.pp("o_proj")
                    .linear(cfg.num_attention_heads * hd, d, false)?,
            ),
            heads: cfg.num_attention_heads,
            kv_heads: cfg.num_kv_heads(),
            head_dim: hd,
        })
    }

    /// `(B, L, D)` at positions `pos..pos+L` → `(B, L, D)`; appends to `cache`
    /// when one is given (one-shot prefills keep no keys and values).
    fn forward(
        &self,
        x: &Tensor,
        pos: usize,
        rot: &Rotary,
        mask: Option<&Tensor>,
        cache: Option<&mut Option<(Tensor, Tensor)>>,
    ) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let hd = self.head_dim;
        let q = self
            .q_proj
            .forward(x)?
            .reshape((b, l, self.heads, hd))?
            .transpose(1, 2)?;
        let k = self
            .k_proj
            .forward(x)?
            .reshape((b, l, self.kv_heads, hd))?
            .transpose(1, 2)?;
        let v = self
            .v_proj
            .forward(x)?
            .reshape((b, l, self.kv_heads, hd))?
            .transpose(1, 2)?;
        let q = rot.apply(&q, pos)?;
        let mut k = rot.apply(&k, pos)?;
        let mut v = v.contiguous()?;
        if let Some(cache) = cache {
            // The cache holds keys and values in the attention's f32, so a
            // decode step converts only its own new position, not the whole
            // cache again (the attention reads k and v in f32 either way).
            k = k.to_dtype(DType::F32)?;
            v = v.to_dtype(DType::F32)?;
            if let Some((ck, cv)) = cache.as_ref() {
                k = Tensor::cat(&[ck, &k], 2)?;
                v = Tensor::cat(&[cv, &v], 2)?;
            }
            *cache = Some((k.clone(), v.clone()));
        }
        let y = match q.track_op() {
            true => self.grouped_attention(&q, &k, &v, mask)?,
            false => self.expanded_attention(&q, &k, &v, mask)?,
        };
        let y = y.transpose(1, 2)?.reshape((b, l, self.heads * hd))?;
        self.o_proj.forward(&y)
    }

    /// Inference: k and v repeated to every query head; q `(B, H, L, hd)`,
    /// k / v `(B, KV, T, hd)` → `(B, H, L, hd)` in q's dtype.
    fn expanded_attention(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, _, _, hd) = q.dims4()?;
        let rep = self.heads / self.kv_heads;
        let (k, v) = if rep > 1 {
            let t = k.dim(2)?;
            let expand = |x: &Tensor| -> Result<Tensor> {
                Ok(x.unsqueeze(2)?
                    .expand((b, self.kv_heads, rep, t, hd))?
                    .reshape((b, self.heads, t, hd))?)
            };
            (expand(k)?, expand(v)?)
        } else {
            (k.clone(), v.clone())
        };
        let in_dtype = q.dtype();
        let q = q.to_dtype(DType::F32)?;
        let k = k.to_dtype(DType::F32)?;
        let v = v.to_dtype(DType::F32)?;
        let att = probs(&(q.matmul(&k.t()?)? / (hd as f64).sqrt())?, mask)?;
        Ok(att.matmul(&v.contiguous()?)?.to_dtype(in_dtype)?)
    }

    /// Training: the same function with the query heads of one kv head
    /// stacked along the rows (`(B, KV, rep·L, hd)`, a free reshape), so k and
    /// v are neither copied per head forward nor summed back per head
    /// backward, and q is scaled instead of the L² scores. In f32 on the CPU
    /// the scores, softmax and values are one graph node (`fused::attention`).
    fn grouped_attention(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, _, l, hd) = q.dims4()?;
        let (kv, rep) = (self.kv_heads, self.heads / self.kv_heads);
        let t = k.dim(2)?;
        let in_dtype = q.dtype();
        let q = (q.to_dtype(DType::F32)? / (hd as f64).sqrt())?
            .contiguous()?
            .reshape((b, kv, rep * l, hd))?;
        let k = k.to_dtype(DType::F32)?;
        let v = v.to_dtype(DType::F32)?.contiguous()?;
        let fits =
            mask.is_none_or(|m| fused::eligible(m) && fused::mask_fits(&[b, self.heads, l, t], m));
        let y = if fused::eligible(&q) && fits {
            fused::attention(&q, &k, &v, mask, self.heads)?
        } else {
            let att = probs(&q.matmul(&k.t()?)?.reshape((b, self.heads, l, t))?, mask)?;
            att.reshape((b, kv, rep * l, t))?.matmul(&v)?
        };
        Ok(y.reshape((b, self.heads, l, hd))?.to_dtype(in_dtype)?)
    }
}

/// Attention probabilities from scaled scores `(B, H, L, T)` and an optional
/// additive mask.
fn probs(scores: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    match mask {
        Some(m) => ops::masked_softmax(scores, m),
        None => ops::softmax_last_dim(scores),
    }
}

struct Mlp {
    gate_proj: Proj,
    up_proj: Proj,
    down_proj: Proj,
}

impl Mlp {
    fn load(vb: Vb, cfg: &LlmConfig) -> Result<Self> {
        let (d, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate_proj: Proj::Dense(vb.pp("gate_proj").linear(d, i, false)?),
            up_proj: Proj::Dense(vb.pp("up_proj").linear(d, i, false)?),
            down_proj: Proj::Dense(vb.pp("down_proj").linear(i, d, false)?),
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (g, u) = (self.gate_proj.forward(x)?, self.up_proj.forward(x)?);
        let tracked = g.track_op() || u.track_op();
        let y = match tracked && fused::eligible(&g) && fused::eligible(&u) {
            true => fused::swiglu(&g, &u)?,
            false => (candle_nn::ops::silu(&g)? * u)?,
        };
        self.down_proj.forward(&y)
    }
}

fn rms_norm(vb: Vb, cfg: &LlmConfig) -> Result<RmsNorm> {
    RmsNorm::load(vb, cfg.hidden_size, cfg.rms_norm_eps)
}

struct Layer {
    input_layernorm: RmsNorm,
    self_attn: Attention,
    post_attention_layernorm: RmsNorm,
    mlp: Mlp,
}

/// The decoder: embeddings, layers, final norm, LM head.
pub struct Llama {
    embed_tokens: Embedding,
    layers: Vec<Layer>,
    norm: RmsNorm,
    lm_head: Proj,
    rotary: Rotary,
    cfg: LlmConfig,
    span: tracing::Span,
}

impl Llama {
    /// Loads HF LLaMA names (`model.embed_tokens`, `model.layers.N…`, `model.norm`,
    /// `lm_head`) from `vb` (the checkpoint root).
    pub fn load(vb: Vb, cfg: &LlmConfig) -> Result<Self> {
        let m = vb.pp("model");
        let emb = m.pp("embed_tokens").get_init(
            (cfg.vocab_size, cfg.hidden_size),
            "weight",
            Init::Normal(1.0),
        )?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let l = m.pp("layers").pp(i);
                Ok(Layer {
                    input_layernorm: rms_norm(l.pp("input_layernorm"), cfg)?,
                    self_attn: Attention::load(l.pp("self_attn"), cfg)?,
                    post_attention_layernorm: rms_norm(l.pp("post_attention_layernorm"), cfg)?,
                    mlp: Mlp::load(l.pp("mlp"), cfg)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let lm_w = if cfg.tie_word_embeddings {
            emb.clone()
        } else {
            vb.pp("lm_head")
                .get((cfg.vocab_size, cfg.hidden_size), "weight")?
        };
        Ok(Self {
            embed_tokens: Embedding::new(emb, cfg.hidden_size),
            layers,
            norm: rms_norm(m.pp("norm"), cfg)?,
            lm_head: Proj::Dense(vb.make_linear(lm_w, None)?),
            rotary: Rotary::new(cfg, vb.dtype(), vb.device())?,
            cfg: cfg.clone(),
            span: tracing::span!(tracing::Level::TRACE, "llm"),
        })
    }

    /// Loads the decoder from a llama.cpp GGUF file (`token_embd`, `blk.N.attn_q`,
    /// …, `output_norm`, `output`): quantized tensors stay quantized, Q/K keep
    /// llama.cpp's row permutation and the interleaved rotary layout undoes it.
    /// Shapes and hyper-parameters are checked against `cfg`.
    pub fn from_gguf(
        path: &std::path::Path,
        cfg: &LlmConfig,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        use candle_core::quantized::gguf_file;
        let file = path.display().to_string();
        let werr = |m: String| Error::Weights {
            file: file.clone(),
            message: m,
        };
        let mut f = std::fs::File::open(path).map_err(|e| Error::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let content = gguf_file::Content::read(&mut f).map_err(|e| werr(e.to_string()))?;
        for (key, want) in [
            ("llama.embedding_length", cfg.hidden_size),
            ("llama.block_count", cfg.num_hidden_layers),
            ("llama.attention.head_count", cfg.num_attention_heads),
            ("llama.attention.head_count_kv", cfg.num_kv_heads()),
            ("llama.feed_forward_length", cfg.intermediate_size),
        ] {
            if let Some(v) = content.metadata.get(key) {
                let got = v.to_u32().map_err(|e| werr(format!("{key}: {e}")))? as usize;
                if got != want {
                    return Err(werr(format!("{key} is {got}, config.json says {want}")));
                }
            }
        }
        let mut get = |name: &str, shape: (usize, usize)| -> Result<QTensor> {
            if !content.tensor_infos.contains_key(name) {
                return Err(Error::MissingTensor {
                    name: name.to_string(),
                    file: file.clone(),
                });
            }
            let t = content
                .tensor(&mut f, name, device)
                .map_err(|e| werr(format!("tensor `{name}`: {e}")))?;
            let dims = t.shape().dims().to_vec();
            let want = [shape.0, shape.1];
            // Norms are 1-D: compare element counts there.
            let ok = if shape.0 == 1 {
                dims.iter().product::<usize>() == shape.1
            } else {
                dims == want
            };
            if !ok {
                return Err(Error::TensorShape {
                    name: name.to_string(),
                    file: file.clone(),
                    expected: want.to_vec(),
                    actual: dims,
                });
            }
            Ok(t)
        };
        let (d, i, hd) = (cfg.hidden_size, cfg.intermediate_size, cfg.head_dim());
        let kv = cfg.num_kv_heads() * hd;
        let q = cfg.num_attention_heads * hd;
        let proj = |t: QTensor| -> Result<Proj> { Ok(Proj::Quant(QMatMul::from_qtensor(t)?)) };
        let norm = |t: QTensor| -> Result<RmsNorm> {
            Ok(RmsNorm::from_weight(
                t.dequantize(device)?.flatten_all()?.to_dtype(dtype)?,
                cfg.rms_norm_eps,
            ))
        };
        let emb_q = get("token_embd.weight", (cfg.vocab_size, d))?;
        let emb = emb_q.dequantize(device)?.to_dtype(dtype)?;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for n in 0..cfg.num_hidden_layers {
            let b = format!("blk.{n}.");
            layers.push(Layer {
                input_layernorm: norm(get(&format!("{b}attn_norm.weight"), (1, d))?)?,
                self_attn: Attention {
                    q_proj: proj(get(&format!("{b}attn_q.weight"), (q, d))?)?,
                    k_proj: proj(get(&format!("{b}attn_k.weight"), (kv, d))?)?,
                    v_proj: proj(get(&format!("{b}attn_v.weight"), (kv, d))?)?,
                    o_proj: proj(get(&format!("{b}attn_output.weight"), (d, q))?)?,
                    heads: cfg.num_attention_heads,
                    kv_heads: cfg.num_kv_heads(),
                    head_dim: hd,
                },
                post_attention_layernorm: norm(get(&format!("{b}ffn_norm.weight"), (1, d))?)?,
                mlp: Mlp {
                    gate_proj: proj(get(&format!("{b}ffn_gate.weight"), (i, d))?)?,
                    up_proj: proj(get(&format!("{b}ffn_up.weight"), (i, d))?)?,
                    down_proj: proj(get(&format!("{b}ffn_down.weight"), (d, i))?)?,
                },
            });
        }
        let lm_head = if content.tensor_infos.contains_key("output.weight") {
            proj(get("output.weight", (cfg.vocab_size, d))?)?
        } else {
            Proj::Quant(QMatMul::from_qtensor(emb_q)?)
        };
        let mut rotary = Rotary::new(cfg, dtype, device)?;
        rotary.interleaved = true;
        Ok(Self {
            embed_tokens: Embedding::new(emb, d),
            layers,
            norm: norm(get("output_norm.weight", (1, d))?)?,
            lm_head,
            rotary,
            cfg: cfg.clone(),
            span: tracing::span!(tracing::Level::TRACE, "llm"),
        })
    }

    pub fn config(&self) -> &LlmConfig {
        &self.cfg
    }

    /// Quantizes every linear layer of the decoder and the LM head (not the
    /// embeddings) to `kind` (Q8_0 or Q4K). Returns how many were quantized.
    pub fn quantize(&mut self, kind: GgmlDType) -> Result<usize> {
        let mut n = 0;
        for l in &mut self.layers {
            let a = &mut l.self_attn;
            let m = &mut l.mlp;
            for p in [
                &mut a.q_proj,
                &mut a.k_proj,
                &mut a.v_proj,
                &mut a.o_proj,
                &mut m.gate_proj,
                &mut m.up_proj,
                &mut m.down_proj,
            ] {
                n += p.quantize(kind)?.is_some() as usize;
            }
        }
        n += self.lm_head.quantize(kind)?.is_some() as usize;
        Ok(n)
    }

    /// Token ids `(L)` → embeddings `(L, D)`; ids must be < vocab_size.
    pub fn embed(&self, ids: &[u32]) -> Result<Tensor> {
        if let Some(bad) = ids.iter().find(|i| **i as usize >= self.cfg.vocab_size) {
            return Err(Error::Invalid(format!(
                "token id {bad} is outside the vocabulary of {}",
                self.cfg.vocab_size
            )));
        }
        let t = Tensor::new(ids, self.embed_tokens.embeddings().device())?;
        Ok(self.embed_tokens.forward(&t)?)
    }

    /// Input embeddings `(B, L, D)` at positions `cache.len()..` → final hidden
    /// states `(B, L, D)` after the last RMSNorm; the cache grows by L.
    pub fn forward_embeds(&self, x: &Tensor, cache: &mut KvCache) -> Result<Tensor> {
        let _enter = self.span.enter();
        let (_, l, d) = x.dims3()?;
        if d != self.cfg.hidden_size {
            return Err(Error::Invalid(format!(
                "LLM input width {d}, expected {}",
                self.cfg.hidden_size
            )));
        }
        let pos = cache.len();
        if pos + l > self.cfg.max_position_embeddings {
            return Err(Error::PromptTooLong {
                tokens: pos + l,
                limit: self.cfg.max_position_embeddings,
            });
        }
        let mask = if l > 1 {
            Some(causal_mask(l, pos, x.device())?)
        } else {
            None
        };
        self.forward_masked(x, Some(cache), mask.as_ref())
    }

    /// A batch of left-padded sequences `(B, L, D)` (sequence b starts at
    /// `pads[b]`) → final hidden states `(B, L, D)`. Padding keys are masked, so
    /// a sequence's outputs equal its unpadded forward (RoPE is relative).
    /// Used for batched tracking and for training.
    pub fn forward_left_padded(&self, x: &Tensor, pads: &[usize]) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        if pads.len() != b || pads.iter().any(|p| *p >= l) {
            return Err(Error::Invalid(format!(
                "padding {pads:?} does not fit a batch of {b} sequences of length {l}"
            )));
        }
        if l > self.cfg.max_position_embeddings {
            return Err(Error::PromptTooLong {
                tokens: l,
                limit: self.cfg.max_position_embeddings,
            });
        }
        let mask = left_padded_mask(pads, l, x.device())?;
        self.forward_masked(x, None, Some(&mask))
    }

    /// Sequences of input embeddings `(L_b, D)` of different lengths → their
    /// final hidden states as one left-padded batch `(B, max L, D)` and each
    /// sequence's padding; `None` for no sequences.
    pub fn forward_sequences(&self, seqs: &[Tensor]) -> Result<(Option<Tensor>, Vec<usize>)> {
        if seqs.is_empty() {
            return Ok((None, Vec::new()));
        }
        let lens = seqs
            .iter()
            .map(|s| s.dim(0))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let l = lens.iter().copied().max().unwrap_or(1);
        let d = self.cfg.hidden_size;
        let mut pads = Vec::with_capacity(seqs.len());
        let mut padded = Vec::with_capacity(seqs.len());
        for (s, len) in seqs.iter().zip(&lens) {
            let pad = l - len;
            pads.push(pad);
            padded.push(if pad > 0 {
                Tensor::cat(&[&Tensor::zeros((pad, d), s.dtype(), s.device())?, s], 0)?
            } else {
                s.clone()
            });
        }
        let h = self.forward_left_padded(&Tensor::stack(&padded, 0)?, &pads)?;
        Ok((Some(h), pads))
    }

    fn forward_masked(
        &self,
        x: &Tensor,
        mut cache: Option<&mut KvCache>,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let pos = cache.as_ref().map(|c| c.len()).unwrap_or(0);
        if let Some(c) = cache.as_mut() {
            if c.layers.len() != self.layers.len() {
                c.layers = vec![None; self.layers.len()];
            }
        }
        let mut h = x.to_dtype(self.embed_tokens.embeddings().dtype())?;
        for (i, layer) in self.layers.iter().enumerate() {
            let kv = match cache.as_mut() {
                Some(c) => c.layers.get_mut(i),
                None => None,
            };
            let a = layer.self_attn.forward(
                &layer.input_layernorm.forward(&h)?,
                pos,
                &self.rotary,
                mask,
                kv,
            )?;
            h = (h + a)?;
            let m = layer
                .mlp
                .forward(&layer.post_attention_layernorm.forward(&h)?)?;
            h = (h + m)?;
        }
        self.norm.forward(&h)
    }

    /// Final hidden states `(…, D)` → logits `(…, vocab)` in f32.
    pub fn logits(&self, h: &Tensor) -> Result<Tensor> {
        Ok(self.lm_head.forward(h)?.to_dtype(DType::F32)?)
    }

    /// Greedy decoding after a prompt of input embeddings `(L, D)`: token ids
    /// until EOS (included) or `max_new` tokens.
    pub fn generate_greedy(&self, prompt: &Tensor, max_new: usize) -> Result<Vec<u32>> {
        let mut cache = KvCache::default();
        let mut h = self.forward_embeds(&prompt.unsqueeze(0)?, &mut cache)?;
        let mut out = Vec::new();
        for _ in 0..max_new {
            let last = h.get(0)?.narrow(0, h.dim(1)? - 1, 1)?;
            // `()` u32 on the model's device; it feeds the next step's
            // embedding lookup there, so the only host read per token is the
            // id itself (for the EOS check and the answer).
            let next_t = self.logits(&last)?.squeeze(0)?.argmax(D::Minus1)?;
            let next = next_t.to_scalar::<u32>()?;
            out.push(next);
            if next == self.cfg.eos_token_id || out.len() == max_new {
                break;
            }
            let e = self
                .embed_tokens
                .forward(&next_t.reshape(1)?)?
                .unsqueeze(0)?;
            h = self.forward_embeds(&e, &mut cache)?;
        }
        Ok(out)
    }
}

/// Additive mask `(B, 1, L, L)` for left-padded sequences (sequence b starts
/// at `pads[b]`): causal, padding keys hidden from real queries, and a padding
/// query sees only itself (so its softmax stays finite).
pub fn left_padded_mask(pads: &[usize], l: usize, device: &Device) -> Result<Tensor> {
    let mut v = Vec::with_capacity(pads.len() * l * l);
    for &p in pads {
        for i in 0..l {
            v.extend((0..l).map(|j| {
                if j <= i && (j >= p || j == i) {
                    0f32
                } else {
                    f32::NEG_INFINITY
                }
            }));
        }
    }
    Ok(Tensor::from_vec(v, (pads.len(), 1, l, l), device)?)
}

/// Additive causal mask `(L, pos+L)`: 0 where key ≤ query position, −∞ after.
fn causal_mask(l: usize, pos: usize, device: &Device) -> Result<Tensor> {
    let t = pos + l;
    let v: Vec<f32> = (0..l)
        .flat_map(|i| (0..t).map(move |j| if j <= pos + i { 0.0 } else { f32::NEG_INFINITY }))
        .collect();
    Ok(Tensor::from_vec(v, (l, t), device)?)
}
