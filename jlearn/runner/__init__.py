"""How runs advance: a protocol's runs for many keys and noise levels (jlearn.runner.runs),
advanced in lockstep or one loop per run (jlearn.runner.lanes), driven from host threads in
chunks with progress, sharded over devices, the shared programs of variants kept on disk
(jlearn.runner.programs), and the learner's execution chosen to match."""

from jlearn.runner.runs import (CHUNK_MOVES, EXECUTION, XLA_EXECUTION, Batch, check_sigma,
                                execution, place, run, run_batch)

__all__ = ["CHUNK_MOVES", "EXECUTION", "XLA_EXECUTION", "Batch", "check_sigma", "execution",
           "place", "run", "run_batch"]
