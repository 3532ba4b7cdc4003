"""Rendering beyond one machine on Dask distributed (``pip install 'lightslice-mi[distributed]'``).

.. code-block:: python

    from lightslice_mi import distributed

    with distributed.session(workers=2) as client:              # or session("tcp://host:8786")
        frame = distributed.render("scene.xml", client, spp=4, seed=0)
        frame.image, frame.stats["distributed"]

One frame: LightSlice's per-slice stages (refinement, reconstruction) run on the workers, the global
stages on the client; the image equals the single-process render. Many frames
(:func:`render_frames` with :func:`sensor_frames` or :func:`parameter_frames`): one task per frame.
Workers rebuild scenes from their files (Mitsuba scenes do not pickle), so every machine must see
the scene files and run the same versions (checked on connect).
"""

from lightslice_mi.distributed.client import (
    Rendered,
    SliceRunner,
    check_workers,
    parameter_frames,
    render,
    render_frames,
    sensor_frames,
    session,
)
from lightslice_mi.distributed.spec import FrameSpec

__all__ = ["FrameSpec", "Rendered", "SliceRunner", "check_workers", "parameter_frames", "render",
           "render_frames", "sensor_frames", "session"]
