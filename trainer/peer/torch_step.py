#!/usr/bin/env python3
"""Torch CPU peer of the candle training step of aerodpo-tiny.

Builds the same architecture as `trainer/src/model` from a model config TOML
(clip vision tower with `mlp` projector + qwen3 text decoder, output tied to
the token embedding), the same sequence layout (prefix · 144 image tokens ·
suffix, loss on the action rows only) and the same optimiser step (AdamW with
global-norm clipping), and times forward + backward + step. With --candle BIN
it first runs `BIN step-bench` with the same config, batch and thread count and
prints both, so the two are measured in the same run on the same machine.

    .venv/bin/python trainer/peer/torch_step.py --config configs/small.toml \
        --batch-size 8 --threads 1 --candle target/debug/aerodpo-train

torch is not a project dependency; install it into a local .venv to run this.
"""
import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
import tomllib


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="model config TOML (configs/small.toml, configs/tiny.toml)")
    ap.add_argument("--batch-size", type=int, default=8, help="samples per step")
    ap.add_argument("--steps", type=int, default=10, help="timed steps after two warm-up steps")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (and RAYON_NUM_THREADS for candle)")
    ap.add_argument("--candle", help="path of the aerodpo-train binary to time first")
    ap.add_argument("--unfused", action="store_true", help="also time candle's plain op path (step-bench --unfused)")
    ap.add_argument("--cpu-time", action="store_true",
                    help="also report CPU seconds per step (robust on a shared, loaded machine): torch's from "
                         "process_time around each step, candle's from the child's rusage of a run with --steps "
                         "minus a run with 0 timed steps (setup and warm-up cancel out)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args()

    layout = {"prefix_len": 3, "suffix_len": 35, "action_rows": 9 * a.batch_size}
    candle = candle_unfused = None

    def candle_once(extra, steps):
        env = dict(os.environ, RAYON_NUM_THREADS=str(a.threads))
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        out = subprocess.run(
            [a.candle, "step-bench", "--config", a.config, "--batch-size", str(a.batch_size),
             "--steps", str(steps), "--json"] + extra,
            env=env, check=True, capture_output=True, text=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        return json.loads(out.stdout.strip().splitlines()[-1]), cpu

    def run_candle(extra):
        res, cpu = candle_once(extra, a.steps)
        if a.cpu_time and a.steps > 0:
            _, base = candle_once(extra, 0)
            res["step_cpu_s_mean"] = (cpu - base) / a.steps
        return res

    if a.candle:
        candle = run_candle([])
        layout = {k: candle[k] for k in layout}
        if a.unfused:
            candle_unfused = run_candle(["--unfused"])

    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = tomllib.load(open(a.config, "rb"))
    t, v = cfg["text"], cfg["vision"]
    vocab = 1349

    class Rms(nn.Module):
        def __init__(s, d, eps):
            super().__init__()
            s.w = nn.Parameter(torch.ones(d))
            s.eps = eps

        def forward(s, x):
            return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + s.eps) * s.w

    class VBlock(nn.Module):
        def __init__(s):
            super().__init__()
            e, f = v["hidden_size"], v["intermediate_size"]
            s.ln1, s.ln2 = nn.LayerNorm(e, eps=v["layer_norm_eps"]), nn.LayerNorm(e, eps=v["layer_norm_eps"])
            s.q, s.k, s.v, s.o = (nn.Linear(e, e) for _ in range(4))
            s.up, s.down = nn.Linear(e, f), nn.Linear(f, e)
            s.h = v["num_heads"]

        def forward(s, x):
            b, n, e = x.shape
            h = s.ln1(x)
            sp = lambda z: z.view(b, n, s.h, e // s.h).transpose(1, 2)
            y = F.scaled_dot_product_attention(sp(s.q(h)), sp(s.k(h)), sp(s.v(h)))
            x = x + s.o(y.transpose(1, 2).reshape(b, n, e))
            return x + s.down(F.gelu(s.up(s.ln2(x)), approximate="tanh"))

    class TBlock(nn.Module):
        def __init__(s):
            super().__init__()
            d, hd, eps = t["hidden_size"], t["head_dim"], t["rms_norm_eps"]
            s.nh, s.nkv, s.hd = t["num_heads"], t["num_kv_heads"], hd
            s.n1, s.n2, s.qn, s.kn = Rms(d, eps), Rms(d, eps), Rms(hd, eps), Rms(hd, eps)
            s.q = nn.Linear(d, s.nh * hd, bias=False)
            s.k = nn.Linear(d, s.nkv * hd, bias=False)
            s.v = nn.Linear(d, s.nkv * hd, bias=False)
            s.o = nn.Linear(s.nh * hd, d, bias=False)
            f = t["intermediate_size"]
            s.g, s.u, s.dn = nn.Linear(d, f, bias=False), nn.Linear(d, f, bias=False), nn.Linear(f, d, bias=False)

        def forward(s, x, cos, sin):
            b, l, _ = x.shape
            h = s.n1(x)
            q = s.qn(s.q(h).view(b, l, s.nh, s.hd)).transpose(1, 2)
            k = s.kn(s.k(h).view(b, l, s.nkv, s.hd)).transpose(1, 2)
            vv = s.v(h).view(b, l, s.nkv, s.hd).transpose(1, 2)

            def rope(z):
                z1, z2 = z[..., : s.hd // 2], z[..., s.hd // 2:]
                return torch.cat([z1 * cos - z2 * sin, z1 * sin + z2 * cos], -1)

            q, k = rope(q), rope(k)
            rep = s.nh // s.nkv
            k, vv = k.repeat_interleave(rep, 1), vv.repeat_interleave(rep, 1)
            y = F.scaled_dot_product_attention(q, k, vv, is_causal=True)
            x = x + s.o(y.transpose(1, 2).reshape(b, l, s.nh * s.hd))
            h = s.n2(x)
            return x + s.dn(F.silu(s.g(h)) * s.u(h))

    class Vla(nn.Module):
        def __init__(s):
            super().__init__()
            e, p, d = v["hidden_size"], v["patch_size"], t["hidden_size"]
            g = v["image_size"] // p
            s.patch = nn.Conv2d(3, e, p, stride=p)
            s.pos = nn.Parameter(torch.randn(g * g, e) * 0.3)
            s.pre, s.post = nn.LayerNorm(e, eps=v["layer_norm_eps"]), nn.LayerNorm(e, eps=v["layer_norm_eps"])
            s.vb = nn.ModuleList(VBlock() for _ in range(v["num_layers"]))
            s.mm0, s.mm2 = nn.Linear(e, v["projector_hidden"]), nn.Linear(v["projector_hidden"], d)
            s.emb = nn.Parameter(torch.randn(vocab, d) * 0.3)
            s.tb = nn.ModuleList(TBlock() for _ in range(t["num_layers"]))
            s.norm = Rms(d, t["rms_norm_eps"])

        def forward(s, px, pre, suf, rows, targets):
            x = s.patch(px).flatten(2).transpose(1, 2) + s.pos
            x = s.pre(x)
            for blk in s.vb:
                x = blk(x)
            img = s.mm2(F.gelu(s.mm0(s.post(x)), approximate="tanh"))
            h = torch.cat([s.emb[pre], img, s.emb[suf]], 1)
            b, l, d = h.shape
            hd = t["head_dim"]
            inv = t["rope_theta"] ** (-torch.arange(0, hd // 2, dtype=torch.float32) * 2 / hd)
            ang = torch.arange(l, dtype=torch.float32)[:, None] * inv[None]
            cos, sin = ang.cos(), ang.sin()
            for blk in s.tb:
                h = blk(h, cos, sin)
            h = s.norm(h).reshape(b * l, d)[rows]
            return F.cross_entropy(h @ s.emb.t(), targets)

    m = Vla()
    params = sum(p.numel() for p in m.parameters())
    opt = torch.optim.AdamW(m.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=0.01)
    B, S = a.batch_size, v["image_size"]
    g = torch.Generator().manual_seed(1)
    px = torch.rand(B, 3, S, S, generator=g) * 2 - 1
    pre = torch.randint(0, vocab, (B, layout["prefix_len"]), generator=g)
    suf = torch.randint(0, vocab, (B, layout["suffix_len"]), generator=g)
    L = layout["prefix_len"] + (S // v["patch_size"]) ** 2 + layout["suffix_len"]
    per = max(1, layout["action_rows"] // B)
    rows = torch.tensor([b * L + L - per - 1 + i for b in range(B) for i in range(per)])
    targets = torch.randint(0, vocab, (rows.numel(),), generator=g)
    times = []
    cpu_times = []
    for i in range(a.steps + 2):
        t0 = time.perf_counter()
        c0 = time.process_time()
        opt.zero_grad(set_to_none=True)
        loss = m(px, pre, suf, rows, targets)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
        opt.step()
        if i >= 2:
            times.append(time.perf_counter() - t0)
            cpu_times.append(time.process_time() - c0)
    times.sort()
    med = times[len(times) // 2]
    res = {"impl": "torch", "torch": torch.__version__, "config": a.config, "params": params,
           "batch_size": B, "steps": a.steps, "threads": a.threads, "step_s_median": med,
           "step_s_min": times[0], "samples_per_s": B / med}
    if a.cpu_time:
        res["step_cpu_s_mean"] = sum(cpu_times) / len(cpu_times)
    report = {"torch": res, "candle": candle, "candle_unfused": candle_unfused}
    if a.cpu_time and candle:
        report["candle_over_torch_cpu"] = candle["step_cpu_s_mean"] / res["step_cpu_s_mean"]
    if candle:
        report["candle_over_torch"] = candle["step_s_median"] / med
    if candle_unfused:
        report["candle_unfused_over_torch"] = candle_unfused["step_s_median"] / med
    if a.json:
        print(json.dumps(report))
    else:
        for k in ("candle_unfused", "candle", "torch"):
            r = report[k]
            if r:
                print(f"{k:6} {r['params']} params, batch {B}: {r['step_s_median']:.3f} s/step, "
                      f"{r['samples_per_s']:.1f} samples/s")
        if candle:
            print(f"candle / torch = {report['candle_over_torch']:.2f}")
        if a.cpu_time and candle:
            print(f"candle / torch (CPU seconds per step) = {report['candle_over_torch_cpu']:.2f}")
        if candle_unfused:
            print(f"candle (unfused) / torch = {report['candle_unfused_over_torch']:.2f}")


if __name__ == "__main__":
    sys.exit(main())
