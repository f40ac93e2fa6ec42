"""Hostile files: a seeded fuzz of the scenario and map_server loaders through the CLI (`tvf maps show FILE`).

Random line mutations of every bundled scenario, of a map_server YAML and byte mutations / truncations of its
PGM, plus hand-made hostile documents (deeply nested, huge, alias bombs, binary junk, a PGM header claiming
a gigapixel image).  Every one must end with exit 0 (the mutation left a valid file) or exit 2 with one
``tvf maps: error:`` line — never a traceback, an internal error, or a hang (each case has a time limit).
"""
from __future__ import annotations

import random
import re
import signal

import pytest

from maps.scenario import bundled_dir
from server.cli import main

N_MUTATIONS = 300
SEED = 20261217
LIMIT_S = 10.0  # per case; the loaders answer in well under a second
TOKENS = ["", "-1", "1e999", ".nan", "null", "[]", "{}", "[1, 2]", "'x'", "*a", "&a", "!!python/object:os.system",
          ": :", "- -", "\t", "\x00", "999999999999", "[[[[[[[[", "]]]]", "true", "~", "0x10", "burger", "crazyflie",
          "map: m.yaml", "{{", "'", '"', "\\", "\ufeff", "é"]


class Hang(Exception):
    pass


def _alarm(_signum, _frame):
    raise Hang()


def _mutate_text(rng: random.Random, text: str) -> str:
    lines = text.splitlines(True) or [""]
    for _ in range(rng.randint(1, 4)):
        if not lines:
            lines = [""]
        i = rng.randrange(len(lines))
        op = rng.randrange(6)
        if op == 0:
            del lines[i]
        elif op == 1:
            lines.insert(i, rng.choice(lines))
        elif op == 2:
            s = lines[i]
            j = rng.randrange(len(s) + 1)
            lines[i] = s[:j] + rng.choice(TOKENS) + s[j:]
        elif op == 3:
            s = lines[i]
            j = rng.randrange(len(s) + 1)
            lines[i] = s[:j] + s[j + rng.randint(1, 8):]
        elif op == 4:  # truncation
            lines = lines[:rng.randrange(len(lines) + 1)]
        else:  # a number replaced by an extreme one
            nums = list(re.finditer(r"-?\d+(\.\d+)?", lines[i]))
            if nums:
                m = rng.choice(nums)
                lines[i] = lines[i][:m.start()] + rng.choice(["0", "-5", "1e9", "1e-12", "-0.0", "nan"]) + lines[i][m.end():]
    return "".join(lines)


def _mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 6)):
        op = rng.randrange(4)
        if op == 0 and b:  # header byte
            b[rng.randrange(min(len(b), 40))] = rng.randrange(256)
        elif op == 1:  # truncation
            b = b[:rng.randrange(len(b) + 1)]
        elif op == 2 and b:
            b[rng.randrange(len(b))] = rng.randrange(256)
        else:  # junk inserted after the header
            b = b[:15] + bytes(rng.randrange(256) for _ in range(rng.randint(0, 30))) + b[15:]
    return bytes(b)


def _run_case(path, capsys) -> tuple[int, str]:
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, LIMIT_S)
    try:
        try:
            rc = main(["maps", "show", str(path)])
        except SystemExit as e:  # argparse: not expected here, but report it as a code
            rc = e.code
    except Hang:
        pytest.fail(f"{path}: no answer within {LIMIT_S} s")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    return rc, capsys.readouterr().err


def _assert_clear(rc, err, what):
    assert rc in (0, 2), f"{what}: exit {rc}\n{err}"
    assert "Traceback" not in err and "internal error" not in err, f"{what}:\n{err}"
    if rc == 2:
        errors = [ln for ln in err.splitlines() if ln.startswith("tvf maps: error: ")]
        assert len(errors) == 1 and len(errors[0]) > len("tvf maps: error: ") + 5, f"{what}:\n{err}"


@pytest.fixture(scope="module")
def sources():
    scen = sorted((bundled_dir() / "scenarios").glob("*.yaml"))
    texts = {p.stem: p.read_text() for p in scen}
    maps = bundled_dir() / "maps"
    return texts, (maps / "arena5.yaml").read_text(), (maps / "arena5.pgm").read_bytes()


def test_seeded_mutations_always_give_a_clear_answer(tmp_path, capsys, sources):
    texts, map_yaml, pgm = sources
    rng = random.Random(SEED)
    grid_scenario = texts["map_arena5"].replace("map: arena5.yaml", "map: m.yaml")
    assert grid_scenario != texts["map_arena5"]
    counts = {0: 0, 2: 0}
    for k in range(N_MUTATIONS):
        kind = rng.choice(("scenario", "scenario", "scenario_bytes", "map_yaml", "pgm"))
        (tmp_path / "arena5.pgm").write_bytes(pgm)
        (tmp_path / "m.yaml").write_text(map_yaml)
        if kind == "scenario":
            text = _mutate_text(rng, texts[rng.choice(sorted(texts))])
        elif kind == "scenario_bytes":  # bytes: invalid UTF-8, NULs, truncations anywhere
            text = _mutate_bytes(rng, texts[rng.choice(sorted(texts))].encode())
        else:
            text = grid_scenario
            if kind == "map_yaml":
                (tmp_path / "m.yaml").write_text(_mutate_text(rng, map_yaml))
            else:
                (tmp_path / "arena5.pgm").write_bytes(_mutate_bytes(rng, pgm))
        path = tmp_path / "s.yaml"
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text)
        rc, err = _run_case(path, capsys)
        _assert_clear(rc, err, f"mutation {k} ({kind})")
        counts[rc] += 1
    assert counts[2] > N_MUTATIONS // 3  # the mutations do hit the error paths


def _alias_bomb() -> str:
    s = ("schema: tvf.scenario/1\nname: b\ndescription: d\nworld: {bounds: [0, 0, 1, 1]}\n"
         "team: [{id: r1, type: burger, start: [0.5, 0.5, 0]}]\nparameters:\n  sim:\n    a0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n")
    for i in range(1, 10):
        s += f"    a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]\n"
    return s


@pytest.mark.parametrize("name, content", [
    ("deep_list", "schema: tvf.scenario/1\nteam: " + "[" * 100_000 + "]" * 100_000 + "\n"),
    ("deep_map", "schema: tvf.scenario/1\nteam: " + "{a: " * 20_000 + "1" + "}" * 20_000 + "\n"),
    ("huge", "schema: tvf.scenario/1\ndescription: '" + "x" * (5 * 2 ** 20) + "'\n"),
    ("alias_bomb", _alias_bomb()),
    ("empty", ""),
    ("binary", "\x00\x01\x02\xff\xfe garbage"),
    ("a_list", "- 1\n- 2\n"),
    ("not_utf8", b"schema: tvf.scenario/1\nname: \xff\xfe\n"),
    ("a_folder", None),
])
def test_hostile_scenario_documents(tmp_path, capsys, name, content):
    path = tmp_path / f"{name}.yaml"
    if content is None:
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    rc, err = _run_case(path, capsys)
    assert rc == 2, err
    _assert_clear(rc, err, name)
    if name == "huge":
        assert "MiB limit" in err


@pytest.mark.parametrize("name, pgm", [
    ("gigapixel_header", b"P5\n100000 100000\n255\n" + bytes(16)),
    ("truncated", b"P5\n120 80\n255\n" + bytes(100)),
    ("png", b"\x89PNG\r\n\x1a\n" + bytes(40)),
    ("empty", b""),
    ("ascii_junk", b"P2\n2 2\n255\n1 2 x 4\n"),
])
def test_hostile_map_images(tmp_path, capsys, sources, name, pgm):
    texts, map_yaml, _ = sources
    (tmp_path / "arena5.pgm").write_bytes(pgm)
    (tmp_path / "m.yaml").write_text(map_yaml)
    path = tmp_path / "s.yaml"
    path.write_text(texts["map_arena5"].replace("map: arena5.yaml", "map: m.yaml"))
    rc, err = _run_case(path, capsys)
    assert rc == 2, err
    _assert_clear(rc, err, name)
    assert "arena5.pgm" in err  # the message names the image, not just the YAML


def test_huge_map_yaml_is_refused_before_parsing(tmp_path, capsys, sources):
    texts, map_yaml, pgm = sources
    (tmp_path / "arena5.pgm").write_bytes(pgm)
    (tmp_path / "m.yaml").write_text(map_yaml + "# " + "x" * (2 * 2 ** 20) + "\n")
    path = tmp_path / "s.yaml"
    path.write_text(texts["map_arena5"].replace("map: arena5.yaml", "map: m.yaml"))
    rc, err = _run_case(path, capsys)
    assert rc == 2 and "MiB limit" in err and "m.yaml" in err, err
