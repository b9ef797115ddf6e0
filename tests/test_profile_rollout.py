"""`experiments.profile_rollout --fusions`: fusions of an optimised module are told apart (XLA's own loops, library
dots, library reductions), and a traced bench call attributes its time to fusions of its own program."""
import os

from experiments.bench_rollout import Problem
from experiments.profile_rollout import thunk_kinds, fusion_profile

HLO = """
  %ynn_fusion.21 = f32[1024,200]{1,0} fusion(%a, %b), kind=kCustom, calls=%fc.21, metadata={op_name="jit(run)/vmap()/while/body/closed_call/dot_general" stack_frame_id=626}, backend_config={"outer_dimension_partitions":[],"fusion_config":{"kind":"__ynn_fusion"}}
  %ynn_fusion.7 = f32[1024,4,4]{2,1,0} fusion(%c, %d), kind=kCustom, calls=%fc.7, metadata={op_name="jit(run)/vmap()/while/body/closed_call/reduce_sum" stack_frame_id=675}, backend_config={"outer_dimension_partitions":[],"fusion_config":{"kind":"__ynn_fusion"}}
  %add_maximum_fusion = f32[1024,200]{1,0} fusion(%e), kind=kLoop, calls=%fc.3
  %dot.58 = f32[512,200]{1,0} dot(%f, %g), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  %custom-call.41 = f32[500,2,4]{1,2,0} custom-call(%h, %i), custom_call_target="lapack_strsm_ffi"
  %while.726 = (s32[], f32[4]) while(%t), condition=%cond, body=%body
  ROOT %tuple.1 = (f32[2]) tuple(%add_maximum_fusion)
"""


def test_thunk_kinds_reads_library_and_xla_fusions():
    assert thunk_kinds(HLO) == {"ynn_fusion.21": "library dot", "ynn_fusion.7": "library reduce",
                                 "add_maximum_fusion": "xla fusion", "dot.58": "xla dot",
                                 "custom-call.41": "custom call lapack_strsm_ffi", "tuple.1": "xla tuple"}


def test_a_traced_bench_call_is_attributed_to_its_fusions():
    out = fusion_profile(Problem("constant", 10), batch=2, top=3)
    assert out["fusions"] > 10 and len(out["top"]) == 3
    total = sum(out["us_per_seed_step"].values())
    assert 0 < total
    # the fusions' time (CPU time, summed over threads) fits in the cores the call had
    assert total <= out["wall_us_per_seed_step"] * (os.cpu_count() or 1) * 1.1
