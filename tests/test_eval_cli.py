import argparse
import json

import numpy as np
import pytest

from mambavo.eval import Trajectory, write_euroc, write_kitti, write_tum
from mambavo.eval import cli
from mambavo.eval.plot import top_view_axes


def parser():
    p = argparse.ArgumentParser(prog="mambavo eval")
    cli.add_arguments(p)
    return p


def make_pair(tmp_path, scale=1.0, fmt="tum"):
    t = np.linspace(0, 20, 400)
    pos = np.stack([5 * np.sin(0.2 * t), 3 * np.cos(0.3 * t), 0.2 * np.sin(t)], 1)
    q = np.stack([np.zeros_like(t), np.zeros_like(t), np.sin(0.1 * t), np.cos(0.1 * t)], 1)
    gt = Trajectory.from_poses(np.concatenate([pos, q], 1), 100 + t)
    rng = np.random.default_rng(0)
    noisy = np.concatenate([pos * scale + rng.normal(scale=0.01, size=pos.shape), q], 1)
    est = Trajectory.from_poses(noisy, 100 + t + 0.001)
    writers = {"tum": (write_tum, write_tum), "kitti": (write_kitti, write_kitti),
               "euroc": (write_euroc, write_tum)}
    wg, we = writers[fmt]
    g, e = tmp_path / f"gt.{fmt}", tmp_path / "est.txt"
    wg(g, gt)
    we(e, est)
    return g, e


def test_defaults_and_help():
    a = parser().parse_args(["a", "b"])
    assert (a.format, a.align, a.rpe_delta, a.rpe_unit, a.max_diff, a.json, a.plot) == \
        ("auto", "sim3", 1, "frames", 0.01, False, None)
    assert "--rpe-delta" in parser().format_help()


@pytest.mark.parametrize("fmt", ["tum", "kitti", "euroc"])
def test_json_report(tmp_path, capsys, fmt):
    g, e = make_pair(tmp_path, scale=0.5, fmt=fmt)
    args = parser().parse_args([str(g), str(e), "--format", fmt, "--json"])
    assert cli.run(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["pairs"] == 400
    assert rep["alignment"]["scale"] == pytest.approx(2.0, rel=1e-3)
    assert rep["ate"]["translation"]["rmse"] < 0.05
    assert rep["rpe"]["pairs"] == 399 and rep["rpe"]["delta_unit"] == "frames"
    assert set(rep["ate"]["rotation"]) >= {"rmse", "mean", "median", "std", "min", "max"}


def test_text_report_and_align_none(tmp_path, capsys):
    g, e = make_pair(tmp_path)
    assert cli.run(parser().parse_args([str(g), str(e), "--align", "none",
                                        "--rpe-delta", "2", "--rpe-unit", "m"])) == 0
    out = capsys.readouterr().out
    assert "ATE over 400 pairs" in out and "alignment: none" in out and "delta 2 m" in out


def test_errors_return_nonzero(tmp_path, capsys):
    g, _ = make_pair(tmp_path)
    assert cli.run(parser().parse_args([str(g), str(tmp_path / "missing.txt")])) == 1
    assert "missing.txt" in capsys.readouterr().err
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3 4 5 6 7 8\n1 2 3\n")
    assert cli.run(parser().parse_args([str(g), str(bad), "--format", "tum"])) == 1
    assert "bad.txt:2" in capsys.readouterr().err


def test_plot(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    g, e = make_pair(tmp_path, scale=0.7)
    out = tmp_path / "plot.png"
    assert cli.run(parser().parse_args([str(g), str(e), "--plot", str(out), "--json"])) == 0
    assert json.loads(capsys.readouterr().out)["plot"] == str(out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000


def test_plot_without_matplotlib(tmp_path, monkeypatch, capsys):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name.startswith("matplotlib"):
            raise ImportError("no matplotlib")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    g, e = make_pair(tmp_path)
    assert cli.run(parser().parse_args([str(g), str(e), "--plot", str(tmp_path / "p.png")])) == 1
    assert "pip install" in capsys.readouterr().err


def test_top_view_drops_the_flattest_axis():
    pts = np.stack([np.linspace(0, 10, 5), np.zeros(5), np.linspace(0, 3, 5)], 1)
    assert top_view_axes(pts) == (0, 2)
