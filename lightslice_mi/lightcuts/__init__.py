"""Lightcuts: the light tree, its bounds and the cut search."""
