"""Registers, spills and the instruction mix of the Pallas kernels, compiled for sm_90a without a GPU.

    python benchmarks/kernel_static.py --triton-python VENV/bin/python --out FILE
        [--variants fwd,bwd_energy,bwd_peaks] [--block 128] [--num-warps 4]

JAX lowers each kernel to Triton IR for CUDA on any machine (``lowering_platforms=("cuda",)``);
the ``triton`` package (a separate environment: ``pip install triton==3.6.0``, the version on
the project's GPU machines, not a project dependency) compiles that IR to PTX for an H100/H200
(sm_90a), its bundled ``ptxas -v`` reports registers, stack frame and spills, and ``cuobjdump``
the SASS, whose time loop (the longest backward branch) is counted by opcode. These are the
profiler's static launch facts (registers per thread bound the occupancy); they are no timing.

Variants: ``fwd`` the report kernel; ``bwd_energy`` the adjoint of the energy alone (what
``energy_and_grad`` runs); ``bwd_peaks`` the adjoint with the peak terms (the strict objective).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import io
import json
import pathlib
import re
import subprocess
import sys
import tempfile

_COMPILE = r"""
import json, os, subprocess, sys, time
import triton
from triton.backends.compiler import GPUTarget
import triton.backends.nvidia as nv
src, warps = sys.argv[1], int(sys.argv[2])
t0 = time.time()
k = triton.compile(src, target=GPUTarget("cuda", 90, 32),
                   options={"num_warps": warps, "num_stages": 1})
seconds = time.time() - t0
ptx = src + ".ptx"
open(ptx, "w").write(k.asm["ptx"])
bin_dir = os.path.join(os.path.dirname(nv.__file__), "bin")
cubin = src + ".cubin"
r = subprocess.run([os.path.join(bin_dir, "ptxas"), "-v", "-arch=sm_90a", ptx, "-o", cubin],
                   capture_output=True, text=True, check=True)
sass = subprocess.run([os.path.join(bin_dir, "cuobjdump"), "-sass", cubin],
                      capture_output=True, text=True, check=True).stdout
print(json.dumps({"triton": triton.__version__, "compile_s": seconds, "ptxas": r.stderr,
                  "sass": sass}))
"""


def triton_ir(variant: str, block: int, warps: int) -> str:
    """The Triton IR of one kernel variant, as Pallas prints it, cleaned to parseable MLIR."""
    import jax
    import jax.numpy as jnp
    from jax.experimental import pallas as pl

    from baxter_jax import params
    from baxter_jax.energy import Move
    from baxter_jax.physics import pallas_kernel as pk
    from baxter_jax.physics import rnea
    from baxter_jax.physics.model import mj_model

    cfg = pk.KernelConfig(
        rnea.chain_from_model(mj_model()),
        params.N_SAMPLES,
        block=block,
        num_warps=warps,
        grad_block=block,
        grad_num_warps=warps,
        interpret=False,
    )
    move = Move.of(None, jnp.float32)
    B = jnp.full((4096, 7), 0.015, jnp.float32)
    C = jnp.full((4096, 7), 3.0, jnp.float32)

    def report(b, c):
        return pk.time_integrals(cfg, b, c, move.start_deg, move.end_deg, move.t_final_s)

    def strict_like(b, c):
        e, peak_tau, peak_qd = report(b, c)
        return e.sum() + jnp.sum(peak_tau**2) + peak_qd.sum()

    fn = {
        "fwd": report,
        "bwd_energy": jax.grad(lambda b, c: report(b, c)[0].sum(), argnums=(0, 1)),
        "bwd_peaks": jax.grad(strict_like, argnums=(0, 1)),
    }[variant]
    printed = io.StringIO()
    original = pk.pl.pallas_call
    pk.pl.pallas_call = functools.partial(pl.pallas_call, debug=True)  # prints each module
    try:
        with contextlib.redirect_stdout(printed):
            jax.jit(fn).trace(B, C).lower(lowering_platforms=("cuda",))
    finally:
        pk.pl.pallas_call = original
    module = printed.getvalue().split("The Triton module for pallas_call")[-1]
    module = module[module.index("\n") + 1 :]
    out = []
    for line in module.splitlines():  # drop the pretty-printed locations
        if line.startswith("#loc"):
            continue
        line = re.sub(r' "[^"]*"\(#loc\d*\)| \(#loc\d*\)| #loc\d*| \[unknown\]', "", line)
        out.append(line)
        if line == "}":
            break
    return "\n".join(out) + "\n"


def loop_mix(sass: str) -> dict:
    """Opcode counts of the longest loop (the time loop) of a SASS listing."""
    ins = []
    for line in sass.splitlines():
        m = re.match(r"\s+/\*([0-9a-f]{4,})\*/\s+(.*?);", line)
        if m:
            ins.append((int(m.group(1), 16), m.group(2).strip()))
    loops = []
    for a, text in ins:
        m = re.search(r"BRA\s.*?0x([0-9a-f]+)", text)
        if m and int(m.group(1), 16) < a:
            loops.append((int(m.group(1), 16), a))
    lo, hi = max(loops, key=lambda p: p[1] - p[0])
    body = [t for a, t in ins if lo <= a <= hi]
    ops = collections.Counter(
        re.sub(r"^@!?U?P\w+\s+", "", t).split()[0].split(".")[0] for t in body
    )
    return {
        "instructions_total": len(ins),
        "loop_instructions": len(body),
        "loop_fp32_flops_ffma_as_2": 2 * ops["FFMA"] + ops["FMUL"] + ops["FADD"],
        "loop_opcodes": dict(ops.most_common(25)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--triton-python", required=True, help="a python with triton installed")
    parser.add_argument("--out", required=True)
    parser.add_argument("--variants", default="fwd,bwd_energy,bwd_peaks")
    parser.add_argument("--block", type=int, default=128)
    parser.add_argument("--num-warps", type=int, default=4)
    args = parser.parse_args()
    from baxter_jax.util.info import run_info
    from baxter_jax.util.io import write_json_atomic

    record = {**run_info(), "target": "sm_90a (H100/H200), compiled without a GPU", "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        for variant in args.variants.split(","):
            src = pathlib.Path(tmp) / f"{variant}.ttir"
            src.write_text(triton_ir(variant, args.block, args.num_warps))
            done = subprocess.run(
                [args.triton_python, "-c", _COMPILE, str(src), str(args.num_warps)],
                capture_output=True,
                text=True,
                check=True,
            )
            result = json.loads(done.stdout.strip().splitlines()[-1])
            ptxas = result["ptxas"]
            regs = re.search(r"Used (\d+) registers", ptxas)
            spill = re.search(
                r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes", ptxas
            )
            row = {
                "variant": variant,
                "block": args.block,
                "num_warps": args.num_warps,
                "triton": result["triton"],
                "triton_compile_s": result["compile_s"],
                "registers_per_thread": int(regs.group(1)),
                "stack_frame_bytes": int(spill.group(1)),
                "spill_store_bytes": int(spill.group(2)),
                "spill_load_bytes": int(spill.group(3)),
                "ptxas": ptxas.strip(),
                **loop_mix(result["sass"]),
            }
            record["rows"].append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "loop_opcodes"}), flush=True)
            write_json_atomic(args.out, record)


if __name__ == "__main__":
    sys.exit(main())
