"""The fused kernel (`envs.tracked_fused`) as Triton compiles it for an H100/H200, without a GPU: registers, spills,
shared memory and SASS instructions per step, for a kernel setting.

    python -m experiments.fused_sass 128x4x64-resident64-half-tail [--triton-python /tmp/tv/bin/python] [--out DIR]
                                     [--pip-pipeline]

Pallas lowers the kernel for CUDA on this CPU (its Triton IR); a Triton from pip (not a project dependency: install
``triton==3.6.0`` into a separate virtual environment, e.g. ``python -m venv /tmp/tv && /tmp/tv/bin/pip install
triton==3.6.0``, and pass its python) compiles that IR for sm_90a as XLA's Triton pipeline does: first XLA's
rounding of every unmarked TF32 product's operands (`xla_ttir`), then Triton's ``make_ttir`` passes (pip's Triton
skips them for an IR file; ``--pip-pipeline`` compiles it so). Its bundled ``ptxas -v`` and ``cuobjdump -sass``
report on the result. Pip's Triton is still not the one inside XLA (on the fifteenth session's kernel it reported a
1 344-byte stack where Nsight Compute measured 1 168), so read the numbers as directions for a change, and time the
change on a GPU (BENCHMARKS.md, sixteenth and seventeenth sessions).

Prints one JSON line: the setting, shared memory, registers, stack and spill bytes (ptxas), and the SASS
instructions per warp and step: the time loop's body with its innermost loop counted once per trip (``trips``: the
tile loop's, pads[2] / tile; the loop order's, its chunks but the first; else 1), by opcode.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tempfile

COMPILE = r"""
import sys, triton
from triton.backends.compiler import GPUTarget
from triton._C.libtriton import ir, passes
path, warps, stages, xla = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
if xla:   # XLA's make_ttir (a Triton IR file skips pip Triton's): canonicalise, combine dot + add, CSE, unroll
    from triton.backends.nvidia.compiler import CUDABackend
    ctx = ir.context()
    ir.load_dialects(ctx)
    CUDABackend.load_dialects(None, ctx)
    mod = ir.parse_mlir_module(path, ctx)
    pm = ir.pass_manager(ctx)
    passes.common.add_inliner(pm)
    passes.ttir.add_rewrite_tensor_pointer(pm)
    passes.common.add_canonicalizer(pm)
    passes.ttir.add_combine(pm)
    passes.ttir.add_reorder_broadcast(pm)
    passes.common.add_cse(pm)
    passes.common.add_symbol_dce(pm)
    passes.ttir.add_loop_unroll(pm)
    pm.run(mod, "make_ttir")
    path = path + ".xla.ttir"
    open(path, "w").write(str(mod))
k = triton.compile(path, target=GPUTarget("cuda", 90, 32), options={"num_warps": warps, "num_stages": stages})
open(path + ".ptx", "w").write(k.asm["ptx"])
open(path + ".ttgir", "w").write(k.asm["ttgir"])
print(path)
print(k.metadata.shared)
import os; print(os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin"))
"""

# XLA's Triton pipeline (xla/backends/gpu/codegen/triton/compilation_pipeline_cuda.cc, MakeTTIR) first rounds both
# operands of every TF32 dot to TF32, element by element (round_f32_to_tf32_for_tf32_dot_pass.cc: an inline
# ``cvt.rna.tf32.f32`` per element, 3 SASS instructions on sm_90; its marker string is in jax-cuda12-pjrt 0.10.2's
# xla_cuda_plugin.so). `xla_ttir` writes the same rounding into the Pallas IR, so that pip's Triton compiles what XLA
# does.
DOT = re.compile(r"^(\s*)(%[\w.$]+) = tt\.dot (%[\w.$]+), (%[\w.$]+), (%[\w.$]+), inputPrecision = tf32 : "
                 r"(tensor<[^>]+>) \* (tensor<[^>]+>) -> (tensor<[^>]+>)(.*)$")
ROUND = ('{pad}{new} = tt.elementwise_inline_asm "cvt.rna.tf32.f32 $0, $1;" {{constraints = "=r,r", '
         'packed_element = 1 : i32, pure = true}} {old} : {type} -> {type}')


def xla_ttir(ir: str) -> str:
    """The Triton IR with both operands of each TF32 ``tt.dot`` rounded to TF32 first, as XLA's pipeline does."""
    out, n = [], 0
    for line in ir.splitlines():
        m = DOT.match(line)
        if m:
            pad, res, a, b, c, ta, tb, tr, rest = m.groups()
            ra, rb, n = f"%xla_tf32_{n}", f"%xla_tf32_{n + 1}", n + 2
            out += [ROUND.format(pad=pad, new=ra, old=a, type=ta), ROUND.format(pad=pad, new=rb, old=b, type=tb),
                    f"{pad}{res} = tt.dot {ra}, {rb}, {c}, inputPrecision = tf32 {{tf32_arguments_rounded}} : "
                    f"{ta} * {tb} -> {tr}{rest}"]
        else:
            out.append(line)
    return "\n".join(out) + "\n"


def triton_ir(setting: str, steps: int = 1200) -> tuple[str, tuple, object]:
    """(the kernel's Triton IR, text without locations, for ``setting`` on the bench's DNN problem, lowered for CUDA;
    the parsed setting; the problem's MLPBasis)."""
    import jax._src.pallas.triton.pallas_call_registration as registration

    import envs.tracked_fused as tf
    from experiments.bench_rollout import Problem, parse_phi

    _, fused = parse_phi("dnn_fused:" + setting)
    block, warps, chunk, stages, order, tile, rounding, padding = fused
    padding = padding or tf.default_padding(order)
    lower, modules = registration.lowering.lower_jaxpr_to_triton_module, []

    def capture(*args, **kwargs):
        result = lower(*args, **kwargs)
        modules.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    registration.lowering.lower_jaxpr_to_triton_module = capture
    try:
        problem = Problem("dnn", steps=steps)
        program = tf._fused_program(problem.world, problem.make_reference, steps, block, warps, chunk, stages, order,
                                    tile, False, rounding, padding)
        # several instances: with one, Triton compiles another kernel (a 632-byte stack, not 320, for the default)
        program.trace(problem.wp, problem.cp, problem.keys(8 * block)).lower(lowering_platforms=("cuda",))
    finally:
        registration.lowering.lower_jaxpr_to_triton_module = lower
    return modules[-1], fused, problem.cp.basis


def inner_trips(basis, chunk: int, order: str, tile: int | None) -> int:
    """Trips of the step's innermost loop: the tile loop's (the second layer's padded width over the tile), the
    loop order's (its chunks but the first), else 1."""
    from envs.tracked_fused import TILED_ORDERS, TRANSPOSED_ORDERS, _padded_network

    pads = _padded_network(basis, chunk, tile, order in TRANSPOSED_ORDERS)[3]
    if order in TILED_ORDERS:
        return max(1, -(-pads[2] // (tile or chunk)))
    return max(1, pads[1] // chunk - 1) if order == "loop" else 1


def sass_per_step(sass: str, trips: int) -> collections.Counter:
    """SASS opcodes per step: the outermost backward branch's body (the time loop) with the innermost one's body
    counted ``trips`` times."""
    ins = [(int(m.group(1), 16), m.group(2).strip()) for m in re.finditer(r"/\*([0-9a-f]{4,})\*/\s+([^;]*);", sass)]
    loops = sorted(((int(m.group(1), 16), a) for a, t in ins if (m := re.search(r"BRA (0x[0-9a-f]+)", t))
                    and int(m.group(1), 16) < a - 0x200), key=lambda span: span[1] - span[0])
    if not loops:
        raise ValueError("no loop found in the SASS")

    def opcodes(lo, hi):
        return collections.Counter((t.split()[1] if t.startswith("@") else t.split()[0]).split(".")[0]
                                   for a, t in ins if lo <= a <= hi)

    outer = opcodes(*loops[-1])
    inner = opcodes(*loops[0]) if len(loops) > 1 else collections.Counter()
    return collections.Counter({op: outer[op] + (trips - 1) * inner[op] for op in outer})


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("setting", help="BLOCKxWARPSxCHUNK[xSTAGES][-ORDER[TILE]][-ROUNDING][-PADDING], as "
                                   "bench_rollout's dnn_fused:SETTING")
    p.add_argument("--triton-python", default=os.environ.get("TRITON_PYTHON", "/tmp/tv/bin/python"),
                   help="a python with triton==3.6.0 installed (default $TRITON_PYTHON or /tmp/tv/bin/python)")
    p.add_argument("--out", default=None, help="folder for the IR, TTGIR, PTX and SASS (default: a temporary one)")
    p.add_argument("--pip-pipeline", action="store_true",
                   help="compile the IR as pip's Triton does an IR file (no TF32 rounding, no make_ttir passes), "
                        "not as XLA does")
    args = p.parse_args(argv)
    if not os.path.exists(args.triton_python):
        p.error(f"no python at {args.triton_python}: install triton==3.6.0 into a virtual environment and pass "
                "--triton-python (see this module's docstring)")
    ir, (block, warps, chunk, stages, order, tile, rounding, padding), basis = triton_ir(args.setting)
    out = args.out or tempfile.mkdtemp(prefix="fused_sass_")
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "kernel.ttir")
    with open(path, "w") as fh:
        fh.write(ir if args.pip_pipeline else xla_ttir(ir))
    done = subprocess.run([args.triton_python, "-c", COMPILE, path, str(warps), str(stages),
                           "0" if args.pip_pipeline else "1"], capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"triton could not compile the kernel:\n{done.stderr[-2000:]}")
    path, shared, bin_dir = done.stdout.split()[-3:]
    ptxas = subprocess.run([os.path.join(bin_dir, "ptxas"), "-arch=sm_90a", "-v", path + ".ptx", "-o",
                            path + ".cubin"], capture_output=True, text=True, check=True).stderr
    sass = subprocess.run([os.path.join(bin_dir, "cuobjdump"), "-sass", path + ".cubin"], capture_output=True,
                          text=True, check=True).stdout
    with open(path + ".sass", "w") as fh:
        fh.write(sass)
    number = lambda pattern: int(m.group(1)) if (m := re.search(pattern, ptxas)) else None   # noqa: E731
    trips = inner_trips(basis, chunk, order, tile)
    per_step = sass_per_step(sass, trips)
    row = {"setting": args.setting, "shared_bytes": int(shared), "registers": number(r"Used (\d+) registers"),
           "stack_bytes": number(r"(\d+) bytes stack frame"), "spill_store_bytes": number(r"(\d+) bytes spill stores"),
           "spill_load_bytes": number(r"(\d+) bytes spill loads"), "inner_trips": trips,
           "sass_per_warp_step": sum(per_step.values()), "top_opcodes": dict(per_step.most_common(12)), "files": out}
    print(json.dumps(row))
    return row


if __name__ == "__main__":
    main()
