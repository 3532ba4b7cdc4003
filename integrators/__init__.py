"""Mitsuba integrator plugins of lightslice-mi, one per module, registered on import."""
