"""A missing optional dependency fails at once, with the ``pip install "vapf-env[extra]"`` line
(vapf_env/extras.py), before any work is done."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent("""
    import sys, time
    blocked = sys.argv[1].split(",")
    for name in blocked:
        sys.modules[name] = None  # "import name" now raises ImportError
    what = sys.argv[2]
    t0 = time.time()
    try:
        if what == "vapf-train":
            from train.train import main
            main(["--run-dir", sys.argv[3], "--timesteps", "64", "--no-progress"])
        elif what == "VecFormationEnv":
            import vapf_env
            vapf_env.VecFormationEnv(num_envs=1)
        elif what == "vapf-eval":
            from train.eval import main
            main(["--scenario", "paper", "--policy", "composite", "--seeds", "0-99", "--plot", sys.argv[3],
                  "--no-progress"])
        elif what == "render":
            import vapf_env
            vapf_env.parallel_env("paper", render_mode="rgb_array")
        print("NO ERROR")
    except SystemExit as exc:
        print("EXIT", exc.code)
    except ImportError as exc:
        print("IMPORTERROR", exc)
    print("SECONDS", round(time.time() - t0, 2))
""")


def _run(blocked: str, what: str, arg: str = "") -> tuple[str, str]:
    proc = subprocess.run([sys.executable, "-c", SCRIPT, blocked, what, arg], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    return proc.stdout, proc.stderr


def test_missing_extras_fail_at_once_with_the_install_line(tmp_path):
    out, err = _run("torch", "vapf-train", str(tmp_path / "run"))
    assert 'pip install "vapf-env[train]"' in out + err and "vapf-train needs torch" in out + err
    assert not (tmp_path / "run").exists()  # nothing was written
    out, err = _run("stable_baselines3", "VecFormationEnv")
    assert "IMPORTERROR" in out and "VecFormationEnv needs stable_baselines3" in out
    assert 'pip install "vapf-env[train]"' in out
    out, err = _run("matplotlib", "vapf-eval", str(tmp_path / "figs"))
    assert "EXIT 2" in out and 'pip install "vapf-env[plot]"' in err
    assert float(out.split("SECONDS")[1]) < 5  # before the 100 episodes, not after them
    out, err = _run("matplotlib", "render")
    assert "IMPORTERROR" in out and 'pip install "vapf-env[plot]"' in out
