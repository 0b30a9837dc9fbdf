#!/usr/bin/env python3
"""Golden tensors for crates/pi05 from openpi's PyTorch pi0.5 (PI0Pytorch), tiny config, random weights.

This is our code. It imports openpi from a work tree given on the command line and runs the
reference model unchanged (no openpi code is copied here); it only stubs two JAX-side imports,
wraps two Hugging Face constructors to shrink the hard-coded sizes, re-draws every weight from a
seed, feeds fixed inputs and records outputs (some through forward hooks). See
crates/pi05/tests/data/README.md for what each tensor is.

Set-up (throwaway, outside the repository; this is how the committed files were made):

    mkdir -p /tmp/openpi
    git -C <openpi mirror or clone> archive 15a9616a00943ada6c20a0f158e3adb39df2ccac | tar -x -C /tmp/openpi
    python3 -m venv /tmp/pi05-ref
    /tmp/pi05-ref/bin/pip install torch==2.11.0 transformers==4.53.2 safetensors numpy
    cp -r /tmp/openpi/src/openpi/models_pytorch/transformers_replace/* \
          /tmp/pi05-ref/lib/python3.11/site-packages/transformers/

Generate (any python3 may start it; it re-executes itself under --python with OMP_NUM_THREADS=1):

    nice -n 10 python3 scripts/pi05_golden.py --openpi /tmp/openpi --python /tmp/pi05-ref/bin/python \
        [--out crates/pi05/tests/data] [--report /tmp/pi05_golden_report.md]

Writes OUT/tiny_weights.safetensors (safetensors.torch.save_model of the PI0Pytorch module, fp32)
and OUT/tiny_golden.safetensors (inputs + outputs, fp32 unless noted); the report (markdown) has
the key lists and the fp32-vs-fp64 differences. Deterministic: two runs give byte-identical files.
"""

import argparse
import os
from pathlib import Path
import subprocess
import sys

REPO = Path(__file__).resolve().parent.parent

# ---- the tiny configuration (crates/pi05 uses exactly these numbers) --------------------------
VLM = dict(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)
EXPERT = dict(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16)
VOCAB = 300
VISION = dict(image_size=56, patch_size=14, hidden_size=32, intermediate_size=64,
              num_hidden_layers=2, num_attention_heads=4, projection_dim=VLM["width"])
ACTION_DIM, ACTION_HORIZON = 8, 5
BATCH, NUM_TOKENS = 2, 12
NUM_STEPS = 10
WEIGHT_SEED, INPUT_SEED, WEIGHT_STD = 0, 1, 0.1
# Recorded in the files' metadata when --openpi is not a git checkout (a `git archive` tree):
# the openpi commit the committed files were made from.
OPENPI_COMMIT = "15a9616a00943ada6c20a0f158e3adb39df2ccac"


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--openpi", required=True, type=Path, help="openpi work tree (has src/openpi)")
    p.add_argument("--python", required=True, help="python of the reference venv (torch, patched transformers)")
    p.add_argument("--out", type=Path, default=REPO / "crates/pi05/tests/data")
    p.add_argument("--report", type=Path, default=None, help="also write a markdown summary here")
    p.add_argument("--matmul-precision", default="highest", choices=["highest", "high"],
                   help="torch.set_float32_matmul_precision after construction (PI0Pytorch sets 'high')")
    return p.parse_args()


def reexec_under_venv(args):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PI05_GOLDEN_CHILD="1",
               PYTHONHASHSEED="0")
    env.pop("PYTHONPATH", None)
    os.execve(args.python, [args.python, str(Path(__file__).resolve()), *sys.argv[1:]], env)


# ---- everything below runs inside the reference venv -------------------------------------------

def install_stubs(openpi_src):
    """openpi.models.gemma (JAX/flax) -> get_config for the two tiny variants;
    openpi.models_pytorch.preprocessing_pytorch (imports openpi.shared.image_tools -> JAX) -> unused stub."""
    import dataclasses
    import types

    sys.path.insert(0, str(openpi_src))
    import openpi.models  # noqa: F401  (empty __init__)
    import openpi.models_pytorch  # noqa: F401  (namespace package)

    @dataclasses.dataclass(frozen=True)
    class GemmaVariant:
        width: int
        depth: int
        mlp_dim: int
        num_heads: int
        num_kv_heads: int
        head_dim: int

    variants = {"tiny_vlm": GemmaVariant(**VLM), "tiny_expert": GemmaVariant(**EXPERT)}
    gemma = types.ModuleType("openpi.models.gemma")
    gemma.get_config = lambda variant: variants[variant]
    sys.modules["openpi.models.gemma"] = gemma
    sys.modules["openpi.models"].gemma = gemma

    prep = types.ModuleType("openpi.models_pytorch.preprocessing_pytorch")

    def preprocess_observation_pytorch(*_a, **_k):
        raise RuntimeError("stubbed: golden inputs are fed already preprocessed")

    prep.preprocess_observation_pytorch = preprocess_observation_pytorch
    sys.modules["openpi.models_pytorch.preprocessing_pytorch"] = prep
    sys.modules["openpi.models_pytorch"].preprocessing_pytorch = prep


def install_tiny_constructors():
    """PaliGemmaWithExpertModel hard-codes vocab 257152, vision intermediate 4304 and projection 2048
    and leaves SigLIP at So400m sizes: adjust the HF config objects right before the real classes
    are built, by rebinding the two names in gemma_pytorch's namespace."""
    import openpi.models_pytorch.gemma_pytorch as gp

    real_paligemma, real_gemma_lm = gp.PaliGemmaForConditionalGeneration, gp.GemmaForCausalLM

    def paligemma_tiny(config):
        config.text_config.vocab_size = VOCAB
        config._vocab_size = VOCAB  # noqa: SLF001  (openpi sets it too; unused by transformers 4.53.2)
        config.image_token_index = VOCAB  # openpi: = vocab size; unused by embed_image / embed_language_tokens
        vc = config.vision_config
        for k, v in VISION.items():
            setattr(vc, k, v)
        config.projection_dim = VISION["projection_dim"]
        config.hidden_size = VLM["width"]
        config.text_config.num_image_tokens = (vc.image_size // vc.patch_size) ** 2
        return real_paligemma(config=config)

    def gemma_lm_tiny(config):
        config.vocab_size = VOCAB
        return real_gemma_lm(config=config)

    gp.PaliGemmaForConditionalGeneration = paligemma_tiny
    gp.GemmaForCausalLM = gemma_lm_tiny
    return gp


class Hooks:
    def __init__(self):
        self.handles, self.rec = [], {}

    def fwd(self, module, name_in, name_out, first_only=True):
        def hook(_m, inp, out):
            if first_only and (name_out or name_in) in self.rec:
                return
            if name_in:
                self.rec[name_in] = inp[0].detach().clone()
            if name_out:
                o = out[0] if isinstance(out, tuple) else out
                self.rec[name_out] = o.detach().clone()
        self.handles.append(module.register_forward_hook(hook))

    def clear(self):
        for h in self.handles:
            h.remove()
        self.handles, self.rec = [], {}


def run_reference(model, torch, inp, dtype):
    """All golden outputs for one dtype (float32 or float64). `inp` holds fp32 / int / bool tensors."""
    import types

    cast = (lambda t: t.to(dtype) if t.is_floating_point() else t)
    x = {k: cast(v) for k, v in inp.items()}
    images = [x["image_0"], x["image_1"]]
    img_masks = [x["image_masks"][:, 0], x["image_masks"][:, 1]]
    obs = types.SimpleNamespace(images=images, image_masks=img_masks, tokens=x["tokens"],
                                token_mask=x["token_mask"], state=x["state"])
    model._preprocess_observation = (  # noqa: SLF001
        lambda o, *, train=True: (list(o.images), list(o.image_masks), o.tokens, o.token_mask, o.state))

    pwe = model.paligemma_with_expert
    lm, expert = pwe.paligemma.language_model, pwe.gemma_expert.model
    out, hooks = {}, Hooks()

    # openpi casts the expert's last hidden state to float32 before action_out_proj (and sample_actions
    # keeps its time in float32): no-ops at fp32; in the fp64 pass they would be dtype errors.
    h_cast = model.action_out_proj.register_forward_pre_hook(
        lambda m, a: (a[0].to(m.weight.dtype),) + tuple(a[1:]))

    with torch.no_grad():
        # 1. image embedding and SigLIP last hidden state
        hooks.fwd(pwe.paligemma.model.multi_modal_projector, "vision_last_hidden_0", None)
        out["image_emb_0"] = pwe.embed_image(images[0])
        out["vision_last_hidden_0"] = hooks.rec["vision_last_hidden_0"]
        hooks.clear()
        # 2. prefix
        pe, ppm, pam = model.embed_prefix(images, img_masks, x["tokens"], x["token_mask"])
        out.update(prefix_embs=pe, prefix_pad_masks=ppm, prefix_att_masks=pam)
        # 3. suffix at the training x_t
        t = x["time"][:, None, None]
        x_t = t * x["noise"] + (1 - t) * x["actions"]
        se, spm, sam, cond = model.embed_suffix(x["state"], x_t, x["time"])
        out.update(x_t=x_t, suffix_embs=se, suffix_pad_masks=spm, suffix_att_masks=sam, adarms_cond=cond)
        # 4./5. the training forward (loss), with hooks
        hooks.fwd(lm.layers[0].self_attn.o_proj, "attn_in_vlm_0", "attn_out_vlm_0")
        hooks.fwd(expert.layers[0].self_attn.o_proj, "attn_in_expert_0", "attn_out_expert_0")
        hooks.fwd(expert.norm, None, "suffix_out")
        hooks.fwd(model.action_out_proj, None, "v_t")
        kw, real_pwe_forward = {}, pwe.forward  # PI0Pytorch calls .forward() directly: hooks would not fire

        def pwe_forward(**k):
            kw.update(k)
            return real_pwe_forward(**k)

        pwe.forward = pwe_forward
        out["loss"] = model.forward(obs, x["actions"], noise=x["noise"], time=x["time"])
        del pwe.forward
        out.update(hooks.rec)
        out["attention_mask_2d"] = kw["attention_mask"][:, 0] == 0  # 0 where allowed, -2.3819763e38 where not
        out["position_ids"] = kw["position_ids"]
        hooks.clear()

    # 6./7. sampling (sample_actions is @torch.no_grad); velocity_t1 from an action_out_proj hook
    hooks.fwd(model.action_out_proj, None, "velocity_t1")
    real_step = model.denoise_step
    steps = {"t": [], "v": [], "kv": None}

    def denoise_step(state, prefix_pad_masks, past_key_values, x_t, timestep):
        if steps["kv"] is None:
            k0, v0 = past_key_values[0]
            steps["kv"] = (k0.clone(), v0.clone())
        steps["t"].append(timestep[0].clone())
        v = real_step(state, prefix_pad_masks, past_key_values, x_t, timestep.to(x_t.dtype))
        steps["v"].append(v.clone())
        return v

    model.denoise_step = denoise_step
    out["sample"] = model.sample_actions(torch.device("cpu"), obs, noise=x["noise"], num_steps=NUM_STEPS)
    del model.denoise_step
    out["velocity_t1"] = hooks.rec["velocity_t1"]
    hooks.clear()
    h_cast.remove()
    out["prefix_k_0"], out["prefix_v_0"] = steps["kv"]
    out["sample_times"] = torch.stack(steps["t"])
    out["sample_velocities"] = torch.stack(steps["v"])
    return out


def make_inputs(torch):
    g = torch.Generator().manual_seed(INPUT_SEED)
    shape = (BATCH, 3, VISION["image_size"], VISION["image_size"])
    inp = {
        "image_0": torch.rand(shape, generator=g) * 2 - 1,
        "image_1": torch.rand(shape, generator=g) * 2 - 1,
        "tokens": torch.randint(0, VOCAB, (BATCH, NUM_TOKENS), generator=g, dtype=torch.int64),
        "state": torch.randn(BATCH, ACTION_DIM, generator=g),
        "actions": torch.randn(BATCH, ACTION_HORIZON, ACTION_DIM, generator=g),
        "noise": torch.randn(BATCH, ACTION_HORIZON, ACTION_DIM, generator=g),
        "time": torch.tensor([0.3, 0.85], dtype=torch.float32),
    }
    im = torch.ones(BATCH, 2, dtype=torch.bool)
    im[1, 1] = False
    tm = torch.ones(BATCH, NUM_TOKENS, dtype=torch.bool)
    tm[1, 8:] = False
    inp["image_masks"], inp["token_mask"] = im, tm
    return inp


def build_model(torch, pp, precision):
    import types

    cfg = types.SimpleNamespace(pi05=True, paligemma_variant="tiny_vlm", action_expert_variant="tiny_expert",
                                dtype="float32", action_dim=ACTION_DIM, action_horizon=ACTION_HORIZON,
                                pytorch_compile_mode=None)
    model = pp.PI0Pytorch(cfg)
    torch.set_float32_matmul_precision(precision)  # PI0Pytorch.__init__ set "high"
    return model


def canonical_header(path):
    """safetensors (Rust) writes __metadata__ from a HashMap, in a random order: sort it in place so
    that two runs give byte-identical files (same header length, tensor entries untouched)."""
    import json

    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    if "__metadata__" in header:
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":")).encode()
    assert len(text) == len(raw[8:8 + n].rstrip()), "header changed length"
    path.write_bytes(raw[:8] + text + b" " * (n - len(text)) + raw[8 + n:])
    path.chmod(0o644)  # safetensors creates the file 0600


def generate(args):
    import hashlib
    import json

    import torch

    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    install_stubs(args.openpi / "src")
    install_tiny_constructors()
    import openpi.models_pytorch.pi0_pytorch as pp
    import safetensors.torch as st
    import transformers

    assert "jax" not in sys.modules and "flax" not in sys.modules, "JAX must not be imported"

    model = build_model(torch, pp, args.matmul_precision)
    torch.manual_seed(WEIGHT_SEED)
    for _name, p in model.named_parameters():
        p.data = torch.randn_like(p) * WEIGHT_STD
    model.eval()

    commit = subprocess.run(["git", "-C", str(args.openpi), "rev-parse", "HEAD"], capture_output=True, text=True)
    commit = commit.stdout.strip() if commit.returncode == 0 else OPENPI_COMMIT
    meta = {"generator": "scripts/pi05_golden.py", "torch": torch.__version__,
            "transformers": transformers.__version__, "python": sys.version.split()[0],
            "openpi_commit": commit}

    args.out.mkdir(parents=True, exist_ok=True)
    wpath = args.out / "tiny_weights.safetensors"
    st.save_model(model, str(wpath), metadata=dict(meta))
    canonical_header(wpath)

    inp = make_inputs(torch)
    g32 = run_reference(model, torch, inp, torch.float32)

    # the saved file must load back into a freshly built model (openpi's loader: load_model, strict)
    fresh = build_model(torch, pp, args.matmul_precision)
    missing, unexpected = st.load_model(fresh, str(wpath))
    assert not missing and not unexpected, (missing, unexpected)
    fresh.eval()
    with torch.no_grad():
        for (n1, p1), (n2, p2) in zip(model.state_dict().items(), fresh.state_dict().items(), strict=True):
            assert n1 == n2 and torch.equal(p1, p2), n1
    del fresh

    def to_file(t):
        t = t.detach().contiguous()
        return t.to(torch.uint8) if t.dtype == torch.bool else t

    golden = {k: to_file(v) for k, v in inp.items()}
    for k, v in g32.items():
        golden[k] = to_file(v)
        if k.endswith("_masks") and v.is_floating_point():  # suffix_att_masks comes out float
            golden[k] = v.to(torch.uint8).contiguous()
    gpath = args.out / "tiny_golden.safetensors"
    st.save_file(golden, str(gpath), metadata=dict(meta))
    canonical_header(gpath)

    # fp64 pass for the noise budget
    model.double()
    g64 = run_reference(model, torch, inp, torch.float64)
    diffs = {}
    for k, a in g32.items():
        if not a.is_floating_point() or k.endswith("_masks") or k == "sample_times":
            continue
        b = g64[k]
        d = (a.double() - b).abs()
        ref = b.abs()
        diffs[k] = dict(max_abs=d.max().item(), max_ref=ref.max().item(),
                        rel_norm=(d.max() / ref.max()).item(),
                        rel_elem=(d / ref.clamp_min(1e-3 * ref.max())).max().item())

    lines = [f"# pi05 golden report\n", "```", json.dumps(meta, indent=1), "```\n"]
    for path in (wpath, gpath):
        lines.append(f"- {path.name}: {path.stat().st_size} bytes, sha256 {hashlib.sha256(path.read_bytes()).hexdigest()}")
    lines.append(f"\nprefix length {g32['prefix_embs'].shape[1]}; sample_times {[round(v, 9) for v in g32['sample_times'].tolist()]}")
    lines.append(f"vision attn impl: {model.paligemma_with_expert.paligemma.vision_tower.config._attn_implementation}; "  # noqa: SLF001
                 f"lm: {model.paligemma_with_expert.paligemma.language_model.config._attn_implementation}; "  # noqa: SLF001
                 f"expert: {model.paligemma_with_expert.gemma_expert.model.config._attn_implementation}")  # noqa: SLF001
    lines.append("\n## golden tensors\n\n| key | shape | dtype | max abs fp32-fp64 | max abs fp64 | rel (norm) | rel (elem) |\n|---|---|---|---|---|---|---|")
    for k, v in golden.items():
        dd = diffs.get(k)
        ds = f"{dd['max_abs']:.3g} | {dd['max_ref']:.3g} | {dd['rel_norm']:.3g} | {dd['rel_elem']:.3g}" if dd else "- | - | - | -"
        lines.append(f"| {k} | {list(v.shape)} | {str(v.dtype).replace('torch.', '')} | {ds} |")
    wts = st.load_file(str(wpath))
    with open(wpath, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
    lines.append(f"\n## weights ({len(wts)} tensors, {sum(t.numel() for t in wts.values())} numbers)\n")
    lines.append(f"metadata: {json.dumps(header.get('__metadata__', {}), sort_keys=True)}\n")
    for k in sorted(wts):
        lines.append(f"- {k} {list(wts[k].shape)} {str(wts[k].dtype).replace('torch.', '')}")
    report = "\n".join(lines) + "\n"
    if args.report:
        args.report.write_text(report)
    print(report)


def main():
    args = parse_args()
    args.openpi = args.openpi.resolve()
    if os.environ.get("PI05_GOLDEN_CHILD") != "1":
        reexec_under_venv(args)
    generate(args)


if __name__ == "__main__":
    main()
