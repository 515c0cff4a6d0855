"""The scripts: user commands (``commands/``, ``mad-gnn <command>``), the paper's reproduction
(``paper/``), benchmarks (``benchmarks/``) and research probes (``research/``). Importing the package
sets the XLA:CPU flag of ``mad_gnn.xla`` before JAX starts (they run vmapped programs) and turns on
the persistent compilation cache (``mad_gnn.xla.use_compilation_cache``; ``MAD_GNN_CACHE=0`` turns
it off), so a command run a second time does not compile again."""
from mad_gnn.xla import use_compilation_cache, use_safe_cpu_scheduler

use_safe_cpu_scheduler()
use_compilation_cache()
