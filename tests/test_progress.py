"""Progress display (lightslice_mi/progress.py): plain lines where the output is not a terminal, an
overall fraction over the stages, the time left, and a final line of its own."""

from __future__ import annotations

from lightslice_mi import progress as P


def test_plain_lines_a_few_per_stage(capsys, monkeypatch):
    monkeypatch.setattr(P, "display_mode", lambda: "lines")
    p = P.Progress("lightslice", {"a": 1.0, "b": 3.0}, delay=0.0)
    for stage in ("a", "b"):
        for k in range(101):
            p.update(stage, k / 100)
    p.done()
    out = capsys.readouterr().out.splitlines()
    assert 8 <= len(out) <= 11  # start, quarters, end of each stage, and "done"
    assert all(line.startswith("lightslice: ") for line in out)
    assert out[-1].startswith("lightslice: done in")
    assert "overall  25%" in next(line for line in out if line.startswith("lightslice: b   0%"))
    assert "overall 100%" in next(line for line in out if line.startswith("lightslice: b 100%"))


def test_overall_fraction_and_time_left(monkeypatch):
    monkeypatch.setattr(P, "display_mode", lambda: "lines")
    clock = [100.0]
    monkeypatch.setattr(P.time, "perf_counter", lambda: clock[0])
    p = P.Progress("x", {"a": 1.0, "b": 1.0}, delay=0.0)
    p.update("a", 0.0)
    clock[0] = 110.0
    assert p.overall(0.5) == 0.25
    # half of stage a in 10 s: 10 s more for a, then b at the same rate per share: 20 s
    assert abs(p.eta(0.5, clock[0]) - 30.0) < 1e-9


def test_quiet_prints_nothing(capsys, monkeypatch):
    monkeypatch.setattr(P, "_QUIET", True)
    p = P.Progress("x", delay=0.0)
    p.update("a", 0.5)
    p.done()
    assert capsys.readouterr().out == ""


def test_skipped_stages_keep_the_fraction_monotone(monkeypatch):
    # a listed stage the render does not run (LightSlice's glossy stages on a Lambertian scene) is
    # dropped when that is known: the fraction reaches 100 % at the end and never steps back
    monkeypatch.setattr(P, "display_mode", lambda: "lines")
    p = P.Progress("x", {"a": 1.0, "b": 1.0, "glossy": 2.0}, delay=0.0)
    p.update("a", 1.0)
    before = p.overall(1.0)
    p.skip(["glossy", "a"])  # a stage already run stays counted
    assert p.overall(1.0) >= before
    p.update("b", 1.0)
    assert p.overall(1.0) == 1.0
    # a stage that was not listed at all still gets a share, at the cost of a step back
    q = P.Progress("x", {"a": 1.0}, delay=0.0)
    q.update("a", 1.0)
    q.update("unlisted", 0.0)
    assert q.overall(0.0) < 1.0
