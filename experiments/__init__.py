"""The commands (``python -m experiments.<command>``): they set the XLA:CPU flag of
``mad_gnn.xla`` before JAX starts, since they run vmapped programs."""
from mad_gnn.xla import use_safe_cpu_scheduler

use_safe_cpu_scheduler()
