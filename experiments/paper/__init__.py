"""The paper's reproduction and the same studies on any system: the runs and their sweep
(``runs``, ``sweep_cpu.sh``), Table 1 (``evaluate``), the training curves and tables (``report``,
``curves``, ``reference``), the stability figure (``fig_stability``), robustness (``robustness``),
the episode GIFs (``gifs``) and the power grid's results (``power_grid``). ``make paper`` runs them."""
