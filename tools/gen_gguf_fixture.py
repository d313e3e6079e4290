"""Builds tests/fixtures/ckpt-gguf/: the ckpt-f32 checkpoint with its LLM moved into a GGUF file
written by llama.cpp's own `gguf` Python package (the independent peer for the format), converted
the way llama.cpp's convert_hf_to_gguf.py converts a LLaMA: HF names -> GGUF names, Q and K rows
permuted for llama.cpp's interleaved rotary embedding, 2-D weights quantized to Q8_0 with
gguf.quants, norms kept in F32. The vision tower, projector and action head stay in
model.safetensors.

Run by hand: /tmp/pyref/bin/python tools/gen_gguf_fixture.py   (needs: pip install gguf safetensors numpy)
"""
import json
import os
from pathlib import Path

import numpy as np
import gguf
from safetensors.numpy import load_file, save_file

FIX = Path(__file__).resolve().parent.parent / "tests" / "fixtures"
SRC = FIX / "ckpt-f32"
DST = FIX / "ckpt-gguf"


def permute(w, n_head):
    """convert_hf_to_gguf.py LlamaModel.permute: HF rotate-half rows -> interleaved pairs."""
    return w.reshape(n_head, 2, w.shape[0] // n_head // 2, *w.shape[1:]).swapaxes(1, 2).reshape(w.shape)


def main():
    cfg = json.loads((SRC / "config.json").read_text())
    llm = cfg["llm"]
    t = load_file(str(SRC / "model.safetensors"))
    DST.mkdir(exist_ok=True)
    w = gguf.GGUFWriter(str(DST / "llm.gguf"), "llama")
    w.add_context_length(llm["max_position_embeddings"])
    w.add_embedding_length(llm["hidden_size"])
    w.add_block_count(llm["num_hidden_layers"])
    w.add_feed_forward_length(llm["intermediate_size"])
    w.add_head_count(llm["num_attention_heads"])
    w.add_head_count_kv(llm["num_key_value_heads"])
    w.add_layer_norm_rms_eps(llm["rms_norm_eps"])
    w.add_rope_freq_base(llm["rope_theta"])
    w.add_vocab_size(llm["vocab_size"])

    def put(name, arr, quantize):
        arr = np.ascontiguousarray(arr.astype(np.float32))
        if quantize:
            q = gguf.quants.quantize(arr, gguf.GGMLQuantizationType.Q8_0)
            w.add_tensor(name, q, raw_shape=q.shape, raw_dtype=gguf.GGMLQuantizationType.Q8_0)
        else:
            w.add_tensor(name, arr)

    put("token_embd.weight", t["model.embed_tokens.weight"], True)
    put("output_norm.weight", t["model.norm.weight"], False)
    if "lm_head.weight" in t:
        put("output.weight", t["lm_head.weight"], True)
    for i in range(llm["num_hidden_layers"]):
        p = f"model.layers.{i}."
        b = f"blk.{i}."
        put(b + "attn_norm.weight", t[p + "input_layernorm.weight"], False)
        put(b + "ffn_norm.weight", t[p + "post_attention_layernorm.weight"], False)
        put(b + "attn_q.weight", permute(t[p + "self_attn.q_proj.weight"], llm["num_attention_heads"]), True)
        put(b + "attn_k.weight", permute(t[p + "self_attn.k_proj.weight"], llm["num_key_value_heads"]), True)
        put(b + "attn_v.weight", t[p + "self_attn.v_proj.weight"], True)
        put(b + "attn_output.weight", t[p + "self_attn.o_proj.weight"], True)
        put(b + "ffn_gate.weight", t[p + "mlp.gate_proj.weight"], True)
        put(b + "ffn_up.weight", t[p + "mlp.up_proj.weight"], True)
        put(b + "ffn_down.weight", t[p + "mlp.down_proj.weight"], True)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    rest = {k: v for k, v in t.items() if not (k.startswith("model.layers.") or k in
            ("model.embed_tokens.weight", "model.norm.weight", "lm_head.weight"))}
    save_file(rest, str(DST / "model.safetensors"))
    cfg["llm_gguf"] = "llm.gguf"
    (DST / "config.json").write_text(json.dumps(cfg, indent=2))
    # One copy of the tokenizer: link to the one ckpt-f32 links to.
    tok = DST / "tokenizer.json"
    if tok.is_symlink() or tok.exists():
        tok.unlink()
    os.symlink(os.readlink(SRC / "tokenizer.json"), tok)
    print("wrote", DST, sorted(p.name for p in DST.iterdir()))


if __name__ == "__main__":
    main()
