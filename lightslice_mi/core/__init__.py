"""Stages shared by every integrator: gather points, VPLs, the transport matrix A."""
