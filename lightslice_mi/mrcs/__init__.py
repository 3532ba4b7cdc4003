"""Matrix Row-Column Sampling (Hasan, Pellacini & Bala 2007) on the shared core: rows, global clusters."""
