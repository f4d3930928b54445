"""The scenario loader's rule: every file loads or raises a ``ValueError`` naming the file and
the field, without hanging or blowing up (a hang guard and a memory bound, not a timing). The inputs of the loader issue, then a property-based fuzz (hypothesis): a
few hundred examples in the default run, thousands under ``-m slow``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from helpers import hang_guard, peak_memory
from vapf_env.scenarios import MAX_FILE_BYTES, MAX_OBSTACLES, Scenario, get_scenario

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

#: every word a field error names (scenario fields, target and obstacle fields)
FIELDS = ("followers", "leader", "obstacles", "target", "dt", "horizon", "floor", "r_drone", "name", "center",
          "radius", "height", "velocity", "kind", "start", "amplitude", "period", "phase", "points", "speed",
          "duration", "top level", "unknown field")
#: what a file-level error says instead of a field
FILE_ERRORS = ("cannot parse", "not UTF-8", "MAX_FILE_BYTES", "anchors and aliases", "not a regular file",
               "is a directory", "nested too deeply")
HANG_S = 30.0  # s: a hang guard per file (a file loads in milliseconds), not a speed check

VALID = {"followers": [[0, 0, 1.5], [1, 0, 1.5], [0, 1, 1.5]], "leader": [0.3, 0.3, 1.5],
         "obstacles": [{"center": [5, 0, 1.5], "radius": 0.5, "height": 3.0, "velocity": [0, 0.1, 0]}],
         "target": {"kind": "waypoints", "start": [1, 0, 1.5], "points": [[6, 2, 1.5], [10, 0, 1.5]], "speed": 1.0},
         "dt": 0.02, "horizon": 20.0, "floor": True, "r_drone": 0.1}


def check_loads_or_names(path: Path) -> Scenario | None:
    """Load ``path``; a failure must be a ValueError naming the file and a field (or saying what is
    wrong with the file itself), and loading must not hang (:func:`helpers.hang_guard`)."""
    try:
        with hang_guard(HANG_S, f"loading {path}"):
            return Scenario.from_file(path)
    except ValueError as exc:
        msg = str(exc)
        assert str(path) in msg, msg
        assert any(w in msg for w in FIELDS + FILE_ERRORS), msg
        return None


def _write(path: Path, data, fmt: str) -> Path:
    if fmt == "json":
        path.write_text(json.dumps(data))
    else:
        path.write_text(_yaml(data))
    return path


def _yaml(data) -> str:
    """YAML text of ``data`` without anchors (a list used twice is written twice)."""
    import yaml

    class NoAliases(yaml.SafeDumper):
        def ignore_aliases(self, data):
            return True

    return yaml.dump(data, Dumper=NoAliases, allow_unicode=True)


def test_the_valid_file_loads(tmp_path):
    for fmt in ("json", "yaml"):
        s = check_loads_or_names(_write(tmp_path / f"ok.{fmt}", VALID, fmt))
        assert s is not None and s.num_followers == 3 and len(s.obstacles) == 1


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["obstacles"][0].update(radius=10**400), "obstacles[0].radius"),
    (lambda d: d.update(horizon=-(10**400)), "horizon"),
    (lambda d: d["target"].update(points=5), "target.points"),
    (lambda d: d["target"].update(points=[[0, 0, 1]] * 9), "target.points"),
    (lambda d: d.update(followers=[[0, 0, 1]] * 65), "followers"),
    (lambda d: d.update(obstacles=[d["obstacles"][0]] * (MAX_OBSTACLES + 1)), "obstacles"),
    (lambda d: d.update(leader=[1e300, 0, 0]), "leader[0]"),
    (lambda d: d["obstacles"][0].update(velocity=[0, 1e300, 0]), "obstacles[0].velocity[1]"),
    (lambda d: d.update(dt=1e-320), "dt"),
    (lambda d: d.update(horizon=1e300), "horizon"),
    (lambda d: d.update(r_drone="0.1"), "r_drone"),
    (lambda d: d.update(followers="abc"), "followers"),
    (lambda d: d["target"].update(kind=["line"]), "target.kind"),
    (lambda d: d.update({1: 2}), "unknown field"),
    (lambda d: d["target"].update(period=1e-9), "target.period"),
])
def test_bad_values_name_the_file_and_the_field(tmp_path, mutate, field):
    for fmt in ("json", "yaml"):
        data = json.loads(json.dumps(VALID))
        mutate(data)
        path = tmp_path / f"bad.{fmt}"
        if fmt == "json" and any(not isinstance(k, str) for k in data):
            continue  # JSON keys are strings
        _write(path, data, fmt)
        with pytest.raises(ValueError) as info:
            Scenario.from_file(path)
        assert str(path) in str(info.value) and field in str(info.value), str(info.value)


def test_bad_files_are_refused_before_they_are_parsed(tmp_path):
    with pytest.raises(ValueError, match="is a directory"):
        Scenario.from_file(tmp_path)
    (tmp_path / "dir.yaml").mkdir()
    with pytest.raises(ValueError, match="dir.yaml: is a directory"):
        get_scenario(str(tmp_path / "dir.yaml"))
    p = tmp_path / "latin1.yaml"
    p.write_bytes("name: caf\xe9\n".encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin1.yaml: not UTF-8 text \(byte 9"):
        Scenario.from_file(p)
    big = tmp_path / "big.json"
    big.write_text(json.dumps({**VALID, "obstacles": [VALID["obstacles"][0]] * 5000}))
    assert big.stat().st_size > MAX_FILE_BYTES
    with pytest.raises(ValueError, match="MAX_FILE_BYTES"):
        Scenario.from_file(big)
    if hasattr(os, "mkfifo"):
        fifo = tmp_path / "fifo.yaml"
        os.mkfifo(fifo)
        with hang_guard(HANG_S, "opening a FIFO"), pytest.raises(ValueError, match="not a regular file"):
            Scenario.from_file(fifo)  # used to block forever on open()


def test_a_yaml_alias_bomb_is_refused_at_once(tmp_path):
    """484 bytes that expand to 9**9 entries: 121 s and 7.45 GiB before."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 9)]
    p = tmp_path / "bomb.yaml"
    p.write_text("\n".join(lines) + "\nfollowers: *a8\n")
    assert p.stat().st_size < 600
    with peak_memory() as mem, pytest.raises(ValueError, match="bomb.yaml.*anchors and aliases"):
        Scenario.from_file(p)
    assert mem.peak < 4 * 2**20, mem.peak  # refused before construction: 7.45 GiB before
    q = tmp_path / "one_alias.yaml"
    q.write_text("p: &p [0, 0, 1.5]\nfollowers: [*p, [1, 0, 1.5]]\ntarget: {kind: static}\n")
    with pytest.raises(ValueError, match="anchors and aliases"):
        Scenario.from_file(q)


# ----------------------------------------------------------------------------- fuzz
_scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-10**30, max_value=10**30),
                     st.integers().map(lambda k: k * 10**400), st.floats(allow_nan=True, allow_infinity=True),
                     st.floats(min_value=-50, max_value=50), st.text(max_size=8),
                     st.sampled_from(["static", "line", "sinusoid", "circle", "waypoints", "1e999", "NaN"]))
_vec = st.one_of(st.lists(st.floats(min_value=-30, max_value=30), min_size=3, max_size=3),
                 st.lists(_scalars, max_size=4), _scalars)
_any = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                        st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                    max_leaves=12)
_obstacle = st.fixed_dictionaries({"center": _vec, "radius": st.one_of(st.floats(0.1, 2), _scalars),
                                   "height": st.one_of(st.floats(0.1, 5), _scalars)},
                                  optional={"velocity": _vec, "colour": _any})
_target = st.fixed_dictionaries({"kind": st.one_of(st.sampled_from(["static", "line", "sinusoid", "circle",
                                                                    "waypoints"]), _scalars)},
                                 optional={"start": _vec, "velocity": _vec, "amplitude": _vec, "period": _scalars,
                                           "radius": _scalars, "phase": _scalars, "points": st.one_of(
                                               st.lists(_vec, max_size=10), _scalars), "speed": _scalars,
                                           "duration": _scalars})
_scenario = st.fixed_dictionaries(
    {"followers": st.one_of(st.lists(_vec, min_size=0, max_size=5), _any), "target": st.one_of(_target, _any)},
    optional={"leader": _vec, "obstacles": st.one_of(st.lists(_obstacle, max_size=4), _any),
              "dt": st.one_of(st.floats(1e-3, 0.1), _scalars), "horizon": st.one_of(st.floats(0.1, 60), _scalars),
              "floor": st.one_of(st.booleans(), _scalars), "r_drone": _scalars, "name": _any, "extra": _any})
_document = st.one_of(_scenario, _any)


def _render(data, fmt: str) -> bytes:
    if fmt == "json":
        return json.dumps(data, allow_nan=True).encode()
    return _yaml(data).encode()


_file = st.one_of(
    st.tuples(_document, st.sampled_from(["json", "yaml"])).map(lambda t: (_render(*t), t[1])),
    st.tuples(st.binary(max_size=200), st.sampled_from(["json", "yaml"])),
    st.tuples(st.text(alphabet="[]{}:,&*!- \n\"'abc019.eE", max_size=120).map(str.encode),
              st.sampled_from(["json", "yaml"])),
)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def _fuzz_one(fuzz_dir: Path, content: bytes, fmt: str) -> None:
    path = fuzz_dir / f"case.{fmt}"
    path.write_bytes(content)
    check_loads_or_names(path)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_file)
def test_fuzz_every_file_loads_or_names_file_and_field(fuzz_dir, case):
    _fuzz_one(fuzz_dir, *case)


@pytest.mark.slow
@settings(max_examples=4000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_file)
def test_fuzz_thousands_of_files(fuzz_dir, case):
    _fuzz_one(fuzz_dir, *case)
