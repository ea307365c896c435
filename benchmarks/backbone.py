"""DINOv2 backbone throughput: our Flax model vs transformers' PyTorch model on the same weights.

Random weights (a transformers ``Dinov2Model`` converted with our converter, so both run the same
numbers), the same batch, torch.set_num_threads = CPU count (XLA uses all cores too), runs
interleaved, median of ``--repeats``. Ours is jitted with ``dinov2.compiler_options()``, as the
featurizer and the engine jit it; on the CPU it is also timed with XLA's default options. Also
our bf16 mode and, when importable, the classical featurizer. Prints a Markdown table and
writes JSON.

    python benchmarks/backbone.py                       # ViT-S/14 and ViT-B/14 at 224, batch 8
    python benchmarks/backbone.py --variants dinov2_vits14 --repeats 3 --batch 4
    python benchmarks/backbone.py --xla-flags "--xla_cpu_use_onednn=true"
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))


def _args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", default=["dinov2_vits14", "dinov2_vitb14"])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--repeats", type=int, default=5, help="timed runs per method (median reported)")
    p.add_argument("--no-bf16", action="store_true", help="skip our bf16 mode")
    p.add_argument("--xla-flags", default=None, help="extra XLA_FLAGS (set before JAX starts)")
    p.add_argument("--out", default=os.path.join(HERE, "results", "backbone.json"))
    return p.parse_args()


def _import_transformers():
    # The repository's top-level kernels/ package shadows the PyPI `kernels` that transformers
    # probes for; hide it while transformers decides whether hub kernels are available.
    saved = sys.modules.pop("kernels", None)
    sys.modules["kernels"] = None
    try:
        import transformers.models.dinov2.modeling_dinov2  # noqa: F401
    finally:
        del sys.modules["kernels"]
        if saved is not None:
            sys.modules["kernels"] = saved
    import transformers

    return transformers


def main() -> int:
    args = _args()
    if args.xla_flags:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + args.xla_flags).strip()
    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch

    from _common import environment, markdown_table, time_alternating
    from vimex_jax.backbone import convert, dinov2

    tf = _import_transformers()
    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    b, s = args.batch, args.image_size
    rng = np.random.default_rng(0)
    crops = rng.random((b, s, s, 3)).astype(np.float32)
    x_jax = jnp.asarray(crops)
    x_torch = torch.from_numpy(np.ascontiguousarray(crops.transpose(0, 3, 1, 2)))

    options = dinov2.compiler_options()  # what the featurizer and the engine jit with
    rows, results = [], []
    for variant in args.variants:
        ref_cfg = dinov2.config_for(variant)
        torch.manual_seed(0)
        hf = tf.Dinov2Model(
            tf.Dinov2Config(
                hidden_size=ref_cfg.embed_dim,
                num_hidden_layers=ref_cfg.depth,
                num_attention_heads=ref_cfg.num_heads,
                image_size=518,
                use_swiglu_ffn=ref_cfg.ffn == "swiglu",
            )
        ).eval()
        sd = {k: v.detach().numpy() for k, v in hf.state_dict().items()}
        cfg, params = convert.convert_state_dict(sd, variant)
        fns = {}
        def forward(p, x, cfg=cfg, dtype=jnp.float32):
            return dinov2.apply(cfg, p, x, dtype=dtype)

        f32 = jax.jit(forward, compiler_options=options)
        fns["jax fp32"] = lambda f=f32: f(params, x_jax)
        if options:
            plain = jax.jit(forward)
            fns["jax fp32, XLA default options"] = lambda f=plain: f(params, x_jax)
        if not args.no_bf16:
            p16 = dinov2.cast_params(params, jnp.bfloat16)
            b16 = jax.jit(functools.partial(forward, dtype=jnp.bfloat16), compiler_options=options)
            fns["jax bf16"] = lambda f=b16: f(p16, x_jax)

        def torch_run(m=hf):
            with torch.inference_mode():
                return m(pixel_values=x_torch).last_hidden_state

        fns["torch fp32"] = torch_run
        secs = time_alternating(fns, repeats=args.repeats)
        torch_ips = b / secs["torch fp32"]
        for name, sec in secs.items():
            ips = b / sec
            rows.append([variant, name, ips, ips / torch_ips])
            results.append({"variant": variant, "method": name, "images_per_s": ips, "ratio_vs_torch": ips / torch_ips,
                            "seconds_per_batch": sec})

    try:
        from vimex_jax.features.classical import ClassicalFeaturizer
    except ImportError:
        ClassicalFeaturizer = None
    if ClassicalFeaturizer is not None:
        feat = ClassicalFeaturizer()
        crops_c = jnp.asarray(rng.random((b, feat.image_size, feat.image_size, 3)).astype(np.float32))
        sec = time_alternating({"classical": lambda: feat(crops_c)}, repeats=args.repeats)["classical"]
        rows.append(["classical", "jax fp32", b / sec, float("nan")])
        results.append({"variant": "classical", "method": "jax fp32", "images_per_s": b / sec, "seconds_per_batch": sec})

    print(f"batch {b}, {s}x{s}, {args.repeats} interleaved repeats (median), torch threads {threads}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    print(markdown_table(["model", "method", "images/s", "× torch"], rows))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    payload = {"benchmark": "backbone", "environment": environment() | {"torch": torch.__version__, "torch_threads": threads},
               "batch": b, "image_size": s, "repeats": args.repeats, "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "results": results}
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=2, default=float)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
