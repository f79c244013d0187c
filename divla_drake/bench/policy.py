"""``policy`` and ``decoder``: DiVLA policy query latency, and the diffusion decoder alone."""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from divla_drake.bench.common import machine, print_table, repeat_count

POLICY_COLUMNS = [("config", "config", "{}"), ("device", "device", "{}"), ("dtype", "dtype", "{}"),
                  ("mode", "mode", "{}"), ("tokens", "reasoning_tokens", "{:.1f}"),
                  ("median ms", "median_ms", "{:.1f}"), ("p90 ms", "p90_ms", "{:.1f}"),
                  ("queries/s", "queries_per_s", "{:.1f}"), ("actions/s", "actions_per_s", "{:.0f}")]


def _build_model(config: str, device: str, dtype: str | None):
    """An untrained model (random weights, dummy stats) built directly on ``device``."""
    from divla_drake.models.divla.presets import get_config
    from divla_drake.models.divla.testing import DEFAULT_TEXTS, make_untrained_model

    cfg = get_config(config)
    if dtype is not None and cfg.backbone.kind == "qwen2vl":
        cfg.backbone.dtype = dtype
    with torch.device(device):  # allocates a 2B model on the GPU instead of initialising on CPU
        model = make_untrained_model(cfg, DEFAULT_TEXTS)
    if cfg.has_lm:
        # Random weights may emit the eos after a token or two. Zeroing its output row makes its
        # logit 0, below the max of the others, so "reasoning" rows time exactly the cap.
        bb = model.backbone
        head = bb.lm_head if hasattr(bb, "lm_head") else bb.hf.lm_head
        with torch.no_grad():
            head.weight[model.tokenizer.eos_id] = 0
    return model.to(device)


def _time_mode(policy, obs, *, queries: int, warmup: int, mode: str, bar) -> dict[str, Any]:
    sync = torch.cuda.synchronize if policy.model.device.type == "cuda" else (lambda: None)
    policy.reset(seed=0)
    if mode == "cached reasoning":
        policy.infer(obs)  # the first query of an episode fills the cache; not timed
    latencies, tokens = [], []
    for i in range(warmup + queries):
        sync()
        t0 = time.perf_counter()
        policy.infer(obs)
        sync()
        dt = time.perf_counter() - t0
        if i >= warmup:
            latencies.append(dt)
            tokens.append(len(policy._cached_ids or []))
            bar.update(1)
    med = statistics.median(latencies)
    return {"median_ms": 1e3 * med, "p90_ms": 1e3 * float(np.percentile(latencies, 90)),
            "queries_per_s": len(latencies) / sum(latencies), "actions_per_s": policy.n_action_steps / med,
            "reasoning_tokens": float(np.mean(tokens)), "n": len(latencies)}


def bench_policy(config: str = "tiny", *, device: str = "cpu", dtype: str | None = None,
                 reasoning_tokens: int = 12, queries: int = 20, warmup: int = 2,
                 progress: bool = True) -> list[dict[str, Any]]:
    """Times policy queries for one config on one device, in the three reasoning modes.

    Returns:
        One row per mode: config, device, dtype, mode and the timing fields of the table.
    """
    from divla_drake.models.divla.policy import DiVLAPolicy
    from divla_drake.models.divla.testing import fake_obs

    model = _build_model(config, device, dtype)
    obs = fake_obs(model.config)
    has_lm = model.config.has_lm
    modes = {
        f"reasoning ({reasoning_tokens} tok)": {"reasoning_every": 1},
        "cached reasoning": {"reasoning_every": 10**9},
        "no reasoning": {"generate_reasoning": False},
    }
    if not has_lm:
        modes = {"no reasoning": modes["no reasoning"]}
    rows = []
    bar = tqdm(total=len(modes) * queries, desc=f"{config} on {device}", disable=not progress, leave=False)
    for mode, kwargs in modes.items():
        policy = DiVLAPolicy(model, max_reasoning_tokens=reasoning_tokens, **kwargs)
        stats = _time_mode(policy, obs, queries=queries, warmup=warmup, mode=mode, bar=bar)
        dtype_name = model.config.backbone.dtype if model.config.backbone.kind == "qwen2vl" else "float32"
        rows.append({"config": config, "device": device, "dtype": dtype_name, "mode": mode, **stats})
    bar.close()
    return rows


def configure_policy(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="tiny", help="CPU config to time (default: tiny)")
    p.add_argument("--qwen-config", default="qwen2vl-2b", help="Qwen2-VL config for the GPU rows")
    p.add_argument("--qwen-device", default=None,
                   help="device for the Qwen rows (default: cuda if available, else skipped)")
    p.add_argument("--reasoning-tokens", type=int, default=12)
    p.add_argument("--queries", type=int, default=None, help="timed queries per mode (20; --quick: 3)")
    p.add_argument("--warmup", type=int, default=None, help="untimed queries per mode (2; --quick: 1)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (machine: 2 cores)")
    p.add_argument("--policy", action="append", default=None, metavar="SPEC",
                   help="also time this trained policy (any eval --policy spec but expert and ws://), "
                        "by stage; repeatable (default: every shipped checkpoint; 'none': skip them)")


def run_policy(args: argparse.Namespace) -> dict[str, Any]:
    from divla_drake.cli import UsageError

    for spec in args.policy or ():  # before the minutes of timing
        if spec == "expert" or "://" in spec:
            raise UsageError(f"--policy {spec}: bench times a trained policy in this process (a checkpoint "
                             f"or pipeline directory, CKPT?encoder=ENC, CKPT?localizer=LOC)")
    torch.set_num_threads(args.threads)
    common = {"reasoning_tokens": args.reasoning_tokens, "queries": args.queries or (3 if args.quick else 20),
              "warmup": args.warmup if args.warmup is not None else (1 if args.quick else 2),
              "progress": not args.no_progress}
    rows = bench_policy(args.config, device="cpu", **common)
    notes = []
    qdev = args.qwen_device or ("cuda" if torch.cuda.is_available() else None)
    if qdev is None:
        notes.append(f"{args.qwen_config} skipped: CUDA is not available on this machine")
    else:
        dtype = "bfloat16" if qdev == "cuda" else None
        rows += bench_policy(args.qwen_config, device=qdev, dtype=dtype, **common)
    from divla_drake.models.divla.presets import get_config

    cfg = get_config(args.config)
    header = (
        f"policy query latency, batch 1, random weights; torch {torch.__version__}, "
        f"{torch.get_num_threads()} CPU threads; horizon {cfg.decoder.horizon}, "
        f"n_action_steps {cfg.n_action_steps}, DDIM {cfg.decoder.num_inference_steps} steps"
    )
    print_table(rows, header, POLICY_COLUMNS)
    shipped = _run_shipped(args, common)
    for n in notes:
        print(f"note: {n}")
    return {"benchmark": "policy", "machine": machine(), "rows": rows, "policies": shipped, "notes": notes}


def _run_shipped(args: argparse.Namespace, common: dict) -> list[dict[str, Any]]:
    """The trained policies' rows (divla_drake/bench/shipped.py), printed as a second table."""
    from divla_drake.bench.shipped import SHIPPED_COLUMNS, shipped_specs, time_policy

    specs = args.policy or shipped_specs()
    if specs == ["none"]:
        return []
    from divla_drake.cli import UsageError
    from divla_drake.policies.resolve import PolicyLoadError

    rows = []
    for spec in tqdm(specs, desc="trained policies", disable=not common["progress"], leave=False):
        try:
            rows.append(time_policy(spec, queries=common["queries"], warmup=common["warmup"]))
        except PolicyLoadError as e:
            raise UsageError(f"--policy {spec}: {e}") from None
    print()
    print_table(rows, f"trained policies, batch 1, one query from the home pose (reasoning, then actions); "
                      f"{torch.get_num_threads()} CPU threads; medians", SHIPPED_COLUMNS)
    return rows


# --------------------------------------------------------------------------- decoder
DECODER_COLUMNS = [("denoiser", "denoiser", "{}"), ("params", "params", "{:,}"),
                   ("train step ms", "train_step_ms", "{:.1f}"), ("samples/s", "samples_per_s", "{:.0f}"),
                   ("DDIM ms", "ddim_ms", "{:.1f}"), ("train speed-up", "train_speedup", "{:.1f}x")]


def _time_decoder(cfg, emb, cond_dim: int, batch_size: int, steps: int, repeats: int, bar) -> dict[str, Any]:
    from divla_drake.models.divla.action_decoder import ActionDecoder

    torch.manual_seed(0)
    dec = ActionDecoder(cfg, cond_dim, None, (emb,))
    opt = torch.optim.AdamW(dec.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(batch_size, cfg.horizon, emb.action_dim, generator=g) * 2 - 1
    cond, state = torch.randn(batch_size, cond_dim, generator=g), torch.randn(batch_size, emb.state_dim, generator=g)

    def train_step():
        loss = dec.loss(actions, None, cond, state, None, emb.name, generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    train_step()  # warm-up (allocations, diffusers' first call)
    step_s, ddim_s = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            train_step()
        step_s.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        dec.sample(cond[:1], state[:1], None, emb.name, generator=g)
        ddim_s.append(time.perf_counter() - t0)
        bar.update(1)
    step = statistics.median(step_s)
    return {"params": sum(p.numel() for p in dec.parameters()), "batch_size": batch_size,
            "train_step_ms": 1e3 * step, "samples_per_s": batch_size / step,
            "ddim_ms": 1e3 * statistics.median(ddim_s), "train_step_s": step_s}


def bench_decoder(config: str = "tiny", *, batch_size: int = 256, steps: int = 5, repeats: int = 3,
                  progress: bool = True) -> list[dict[str, Any]]:
    """Median training-step and batch-1 sampling times of the config's decoder, per denoiser."""
    import dataclasses

    from divla_drake.models.divla.configuration import DENOISERS, EmbodimentConfig
    from divla_drake.models.divla.presets import get_config

    base = dataclasses.replace(get_config(config).decoder, prediction_type="sample")
    emb, cond_dim = EmbodimentConfig("franka", 10, 10, action_frame="relative"), 128
    rows = []
    bar = tqdm(total=len(DENOISERS) * repeats, desc="decoder", disable=not progress, leave=False)
    for denoiser in DENOISERS:
        rows.append({"denoiser": denoiser, **_time_decoder(dataclasses.replace(base, denoiser=denoiser), emb,
                                                            cond_dim, batch_size, steps, repeats, bar)})
    bar.close()
    unet = next(r for r in rows if r["denoiser"] == "unet")
    for r in rows:
        r["train_speedup"] = unet["train_step_ms"] / r["train_step_ms"]
    return rows


def configure_decoder(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch-size", type=int, default=None, help="decoder training batch (256; --quick: 32)")
    # Shared with `policy` (under `all`, one option serves both).
    if "--config" not in p._option_string_actions:
        p.add_argument("--config", default="tiny", help="whose decoder settings to time (default: tiny)")
        p.add_argument("--threads", type=int, default=2, help="torch CPU threads (machine: 2 cores)")


def run_decoder(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    batch = args.batch_size or (32 if args.quick else 256)
    rows = bench_decoder(args.config, batch_size=batch, steps=1 if args.quick else 5, repeats=repeat_count(args),
                         progress=not args.no_progress)
    print_table(rows, f"diffusion decoder of '{args.config}': training step at batch {batch} (loss, backward, "
                       f"AdamW) and DDIM sampling at batch 1; {torch.get_num_threads()} CPU threads, median of "
                       f"{repeat_count(args)} runs", DECODER_COLUMNS)
    return {"benchmark": "decoder", "machine": machine(), "rows": rows}

