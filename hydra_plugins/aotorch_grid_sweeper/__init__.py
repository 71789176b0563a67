"""aotorch's Hydra sweeper plugin (``hydra/sweeper=aotorch_grid``), found by Hydra's scan of ``hydra_plugins``."""
