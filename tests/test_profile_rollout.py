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


def test_device_events_keep_the_device_processes_only(tmp_path):
    """`--kernels` sums what ran on the GPU: events of ``/device:...`` processes, with the HLO op they name."""
    import gzip
    import json

    from experiments.profile_rollout import device_events, kernel_profile

    events = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
              {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}},
              {"ph": "X", "pid": 1, "tid": 1, "ts": 0, "dur": 500.0, "name": "PjitFunction(run)"},
              {"ph": "X", "pid": 2, "tid": 7, "ts": 1, "dur": 2.0, "name": "loop_add_fusion",
               "args": {"hlo_op": "loop_add_fusion", "hlo_module": "jit_run"}},
              {"ph": "X", "pid": 2, "tid": 7, "ts": 4, "dur": 3.0, "name": "sm90_xmma_gemm", "args": {"hlo_op": "dot.1"}},
              {"ph": "X", "pid": 2, "tid": 8, "ts": 9, "dur": 1.0, "name": "memcpy"}]
    (tmp_path / "plugins").mkdir()
    with gzip.open(tmp_path / "plugins" / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": events}, f)
    assert device_events(str(tmp_path)) == [("loop_add_fusion", "loop_add_fusion", 2e-6), ("sm90_xmma_gemm", "dot.1", 3e-6),
                                            ("memcpy", None, 1e-6)]
    # on this CPU nothing runs on a device: the profile says so instead of attributing host time
    out = kernel_profile(Problem("constant", 5), batch=2, top=3)
    assert out["device_events"] == 0 and out["top"] == [] and out["wall_us_per_seed_step"] > 0
