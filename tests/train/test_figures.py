"""The residual's figures are drawn from run files and rollouts, and refuse what they cannot draw."""

import json

import pytest

pytest.importorskip("matplotlib")

from vapf_env.train.figures import main, plot_seed_curves, plot_seed_scatter  # noqa: E402

PNG = b"\x89PNG"


def _run(d, offset, residual=True):
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"residual": residual}))
    hist = [{"timesteps": 0, "phase": "expert", "scenario": "forest", "formation_error_mean": 0.35}]
    hist += [{"timesteps": t, "phase": "bc" if t == 0 else "rl", "scenario": "forest",
              "formation_error_mean": 0.1 + offset + t * 1e-7} for t in (0, 250, 500)]
    (d / "eval.json").write_text(json.dumps(hist))
    return d


def test_curves_and_scatter_are_written(tmp_path):
    runs = [_run(tmp_path / "s1", 0.0), _run(tmp_path / "s2", 0.02)]
    out = plot_seed_curves(runs, tmp_path / "curves.png")
    assert out.read_bytes()[:4] == PNG
    recs = [{"scenario": "forest", "policy": p, "seed": s, "formation_error_mean": e + s / 100}
            for p, e in (("composite", 0.3), ("residual:a/best/r.zip", 0.1), ("residual:b/best/r.zip", 0.12))
            for s in range(5)]
    out = plot_seed_scatter(recs, tmp_path / "scatter.png", "forest", "composite", {"ppo": "residual:*/best/*"})
    assert out.read_bytes()[:4] == PNG
    with pytest.raises(ValueError, match="no records of the expert"):
        plot_seed_scatter(recs, tmp_path / "x.png", "paper", "composite", {"ppo": "residual:*"})
    with pytest.raises(ValueError, match="group bc"):
        plot_seed_scatter(recs, tmp_path / "x.png", "forest", "composite", {"bc": "residual:*/bc/*"})
    scratch = [_run(tmp_path / "x1", 5.0, residual=False)]
    out = plot_seed_curves(scratch, tmp_path / "scratch.png", expert_from=runs[:1], log=True)
    assert out.read_bytes()[:4] == PNG
    with pytest.raises(ValueError, match="from scratch"):
        plot_seed_curves(runs, tmp_path / "x.png", expert_from=scratch)
    with pytest.raises(ValueError, match="eval.json"):
        plot_seed_curves([tmp_path / "missing"], tmp_path / "x.png")
    two = plot_seed_curves(runs, tmp_path / "two.png", metric=["formation_error_mean", "formation_error_mean"], log=True)
    one = plot_seed_curves(runs, tmp_path / "one.png", log=True)
    height = lambda f: int.from_bytes(f.read_bytes()[20:24], "big")  # noqa: E731 (the PNG IHDR height)
    assert two.read_bytes()[:4] == PNG and height(two) == 2 * height(one)  # a row per metric
    with pytest.raises(ValueError, match="'collisions' is not in the eval.json of"):
        plot_seed_curves(runs, tmp_path / "x.png", metric=["formation_error_mean", "collisions"])


def test_traces_roll_the_policies_out(tmp_path, capsys):
    out = tmp_path / "t.png"
    assert main(["traces", str(out), "--scenario", "paper", "--seed", "0", "--policy", "composite",
                 "--policy", "apf=conventional"]) == 0
    assert out.read_bytes()[:4] == PNG and "wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["curves", str(out), str(tmp_path / "none")])
    with pytest.raises(SystemExit):
        main(["traces", str(out), "--scenario", "nowhere", "--seed", "0", "--policy", "composite"])
    assert "unknown scenario 'nowhere'" in capsys.readouterr().err
