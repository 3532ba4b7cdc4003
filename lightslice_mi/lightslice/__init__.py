"""LightSlice's own stages (the paper's Figure 2): slicing, clustering, lobes."""
