"""Images in and out: EXR/PNG files, error metrics, comparisons, pictures of A."""
