"""Stabilizing, distributed magnitude-and-direction GNN policies (MAD-GNN) in pure JAX.

Importing the package changes no global state. On a CPU, vmapped programs need one XLA flag
(``mad_gnn.xla.use_safe_cpu_scheduler``), which the commands and the tests set.
"""
