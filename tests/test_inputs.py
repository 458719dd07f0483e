"""Inputs that cannot hurt: a corpus of malformed, hostile and merely unusual
configs, command-line flags, URDFs, manifests and tune checkpoints, each with
the one line it must end in (an InputError naming the key or the file; through
the CLI, exit status 2 and no traceback), and a property-based fuzz of the
config and URDF loaders: whatever the input, they return a value or raise an
InputError, never another exception and never a hang."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import pytest

from jdvs import cli, stream, urdf
from jdvs import config as cfgmod
from jdvs.errors import InputError
from jdvs.robot import Robot

# ---------------------------------------------------------------------------
# Configs and flags, through the command line.

CONFIG_CASES = [
    ("seeds inf", "[run]\nseeds = inf", "[run] seeds = inf: must be a finite number"),
    ("duration inf", "[run]\nduration = inf", "[run] duration = inf: must be a finite number"),
    ("duration -inf", "[run]\nduration = -inf", "[run] duration = -inf: must be a finite number"),
    ("seeds huge", "[run]\nseeds = 1e12", "[run] seeds = 1000000000000: must be <= 100000"),
    ("seeds nan", "[run]\nseeds = nan", "[run] seeds = nan: must be a finite number"),
    ("K_P inf", "[controller]\nK_P = inf", "[controller] K_P = inf: must be a finite number"),
    ("K_D nan in a list", "[controller]\nK_D = [1.0, nan]", "[controller] K_D = nan"),
    ("int beyond 64 bits", "[run]\nchunk_size = 99999999999999999999", "[run] chunk_size = 99999999999999999999: out of range"),
    ("a count past the sanity bound", "[chaos]\nlyapunov_renorm_steps = 10000000", "must be <= 1000000"),
    ("dt so small the run is 1e12 steps", "[run]\ndt = 1e-12\nduration = 1.0", "a rollout is at most 1e+08 steps"),
    ("1.4e9 members", "[run]\nomegas = [" + ", ".join(["1.0"] * 1000) + "]\nseeds = 100000",
     "a sweep is at most 1e+07"),
    ("a 20000-item list", "[run]\nomegas = [" + ", ".join(["1.0"] * 20000) + "]", "give at most 10000"),
    ("a 5000-character string", "[robot]\ntip_link = '" + "x" * 5000 + "'", "at most 4096 printable"),
    ("a NUL in a string", '[robot]\ntip_link = "a\\u0000b"', "with a NUL"),
    ("unknown section", "[rnu]\nseeds = 2", "unknown section 'rnu'; did you mean 'run'?"),
    ("misspelt key", "[run]\nseedss = 2", "did you mean 'seeds'?"),
    ("string for a number", "[run]\nseeds = 'two'", "[run] seeds = 'two': expected a number"),
    ("bool for a number", "[run]\nseeds = true", "[run] seeds = True: expected a number"),
    ("number for a bool", "[run]\nhold_prediction = 1", "expected true or false"),
    ("float for an int", "[run]\nseeds = 2.5", "[run] seeds = 2.5: expected an integer"),
    ("not TOML", "[run\nseeds = 2", "not valid TOML"),
    ("a section that is a value", "run = 5", "[run] must be a table"),
    ("a target row of 2", "[target]\npoints = [[0.0, 0.0]]", "expected a list of 3 numbers"),
    ("negative seed", "[run]\nseed = -1", "[run] seed = -1: must be >= 0"),
    ("seed past int32", "[run]\nseed = 2147483647", "[run] seed = 2147483647: must be <="),
    ("a chaos study of 1e6 periods", "[chaos]\nperiods = 1000000", "[chaos] periods:"),
    ("a training rollout of 1e9 s", "[tune]\ntrain_duration = 1e9", "[tune] train_duration:"),
    ("duration not whole steps", "[run]\nduration = 1.0005", "must be a whole number of dt"),
    ("preset and urdf", "[robot]\npreset = 'panda'\nurdf = 'a.urdf'\ntip_link = 'x'", "give one of them"),
    ("an unknown controller", "[run]\ncontrollers = ['DM^-3']", "[run] controllers = 'DM^-3': use one of"),
]


def _cli(argv, capsys) -> tuple[int, str]:
    """(exit status, stderr) of ``jdvs argv`` run in this process."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse's own usage errors
        code = exc.code
    return code, capsys.readouterr().err


def _refused(code: int, err: str, expected: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert expected in err, err


@pytest.mark.parametrize("text, expected", [c[1:] for c in CONFIG_CASES],
                         ids=[c[0] for c in CONFIG_CASES])
def test_a_bad_config_ends_in_one_line_naming_the_key(tmp_path, capsys, text, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    code, err = _cli(["config", "--config", str(path)], capsys)
    _refused(code, err, expected)
    assert str(path) in err  # and the file


FILE_CASES = [
    ("not UTF-8", b"[run]\nduration = 1.0 # \xff\xfe\n", "not UTF-8 text (byte 23)"),
    ("a 2 MB config", b"#" * (2 << 20), "bytes; a config file is at most 1048576 bytes"),
]


@pytest.mark.parametrize("data, expected", [c[1:] for c in FILE_CASES], ids=[c[0] for c in FILE_CASES])
def test_a_bad_config_file_ends_in_one_line_naming_it(tmp_path, capsys, data, expected):
    path = tmp_path / "bad.toml"
    path.write_bytes(data)
    code, err = _cli(["config", "--config", str(path)], capsys)
    _refused(code, err, f"{path}: ")
    assert expected in err


def test_a_folder_or_a_missing_file_as_config(tmp_path, capsys):
    _refused(*_cli(["config", "--config", str(tmp_path)], capsys), f"{tmp_path}: cannot read")
    _refused(*_cli(["config", "--config", str(tmp_path / "no.toml")], capsys), "no such config file")
    _refused(*_cli(["config", "--show", "nope"], capsys), "--show nope: not a shipped config")


def test_an_empty_config_is_the_defaults(tmp_path, capsys):
    """Unusual but valid: an empty file is every default."""
    path = tmp_path / "empty.toml"
    path.write_text("", encoding="utf-8")
    assert cli.main(["config", "--config", str(path)]) == 0
    assert cfgmod.loads(capsys.readouterr().out) == cfgmod.Config()


FLAG_CASES = [
    ("--seed past int32", ["run", "--config", "paper", "--seed", "99999999999999"], "--seed 99999999999999: must be <="),
    ("--dtype float16", ["run", "--dtype", "float16"], "invalid choice: 'float16'"),
    ("--devices 0", ["sweep", "--devices", "0"], "--devices 0: must be in 1 .. 1024"),
    ("--devices 1e6", ["sweep", "--devices", "1000000"], "--devices 1000000: must be in 1 .. 1024"),
    ("--omega nan", ["run", "--config", "paper", "--omega", "nan"], "--omega nan: must be a finite number"),
    ("--duration inf", ["run", "--config", "paper", "--duration", "inf"], "--duration inf: must be a finite number"),
    ("--omega text", ["run", "--omega", "fast"], "invalid float value: 'fast'"),
    ("unknown controller", ["run", "--config", "paper", "--controller", "pid"], "--controller pid"),
]


@pytest.mark.parametrize("argv, expected", [c[1:] for c in FLAG_CASES], ids=[c[0] for c in FLAG_CASES])
def test_a_bad_flag_ends_in_one_line_naming_it(tmp_path, capsys, argv, expected):
    code, err = _cli(argv + ["--out", str(tmp_path / "out")], capsys)
    _refused(code, err, expected)


def test_out_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("x")
    _refused(*_cli(["run", "--out", str(f)], capsys), f"--out {f}: is a file")


# ---------------------------------------------------------------------------
# URDFs.

def _link(name, mass="1.0", inertia=("0.01", "0", "0", "0.01", "0", "0.01")):
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    attrs = " ".join(f'{k}="{v}"' for k, v in zip(keys, inertia))
    return (f'<link name="{name}"><inertial><mass value="{mass}"/><inertia {attrs}/></inertial>'
            "</link>")


def _joint(name, parent, child, kind="revolute", extra='<axis xyz="0 0 1"/>'):
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f"{extra}</joint>")


def _robot(*parts) -> str:
    return '<robot name="r">' + "".join(parts) + "</robot>"


TWO_LINK = (_link("base"), _link("a"))
LAUGHS = ('<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "aaaaaaaaaa">'
          + "".join(f'<!ENTITY a{i} "{("&a;" if i == 0 else f"&a{i - 1};") * 10}">' for i in range(9))
          + ']><robot name="&a8;"/>')
URDF_CASES = [
    ("mimic on the chain", _robot(*TWO_LINK, _joint("j", "base", "a", extra='<mimic joint="k"/>')),
     "joint 'j': <mimic> on the chain to tip_link is not supported"),
    ("billion laughs", LAUGHS, "has a <!DOCTYPE>"),
    ("external entity", '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY e SYSTEM "file:///etc/passwd">]>'
     "<robot>&e;</robot>", "has a <!DOCTYPE>"),
    ("not XML", "<robot><link name='a'></robot>", "not well-formed XML"),
    ("root not robot", "<sdf/>", "root element is <sdf>, expected <robot>"),
    ("two parents", _robot(*TWO_LINK, _link("b"), _joint("j1", "base", "a"), _joint("j2", "b", "a")),
     "link 'a' has two parents"),
    ("negative mass", _robot(_link("base"), _link("a", mass="-1"), _joint("j", "base", "a")),
     "masses must be >= 0 kg"),
    ("NaN mass", _robot(_link("base"), _link("a", mass="nan"), _joint("j", "base", "a")),
     "non-finite number 'nan'"),
    ("inf inertia", _robot(_link("base"), _link("a", inertia=("inf", "0", "0", "1", "0", "1")),
                            _joint("j", "base", "a")), "non-finite number 'inf'"),
    ("non-PSD inertia", _robot(_link("base"), _link("a", inertia=("-1", "0", "0", "1", "0", "1")),
                               _joint("j", "base", "a")), "positive semi-definite"),
    ("floating joint", _robot(*TWO_LINK, _joint("j", "base", "a", kind="floating")), "unsupported type 'floating'"),
    ("unknown joint type", _robot(*TWO_LINK, _joint("j", "base", "a", kind="ball")), "unknown type 'ball'"),
    ("missing child link", _robot(_link("base"), _joint("j", "base", "a")), "child link 'a' not found"),
    ("zero axis", _robot(*TWO_LINK, _joint("j", "base", "a", extra='<axis xyz="0 0 0"/>')), "zero vector"),
    ("garbage axis", _robot(*TWO_LINK, _joint("j", "base", "a", extra='<axis xyz="1 x 0"/>')),
     "malformed number 'x'"),
    ("limits reversed", _robot(*TWO_LINK, _joint("j", "base", "a", extra='<limit lower="1" upper="-1"/>')),
     "lower = 1.0 must be < upper = -1.0"),
    ("a link defined twice", _robot(*TWO_LINK, _link("a"), _joint("j", "base", "a")), "link 'a': defined twice"),
    ("a nameless link", _robot(_link("base"), "<link/>"), "has no name attribute"),
    ("a 65-joint chain", _robot(_link("l0"), *[_link(f"l{i}") + _joint(f"j{i}", f"l{i - 1}", f"l{i}")
                                              for i in range(1, 66)]), "a chain has at most 64"),
]


@pytest.mark.parametrize("text, expected", [c[1:] for c in URDF_CASES], ids=[c[0] for c in URDF_CASES])
def test_a_bad_urdf_raises_one_line_naming_the_file(tmp_path, text, expected):
    path = tmp_path / "arm.urdf"
    path.write_text(text, encoding="utf-8")
    tip = "l65" if 'name="l65"' in text else "a"  # the long chain ends in l65, the others in a
    with pytest.raises(InputError) as err:
        Robot.from_urdf(str(path), tip_link=tip)
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and expected in msg and "\n" not in msg, msg


def test_urdf_file_errors(tmp_path, monkeypatch):
    path = tmp_path / "arm.urdf"
    path.write_bytes(_robot(*TWO_LINK, _joint("j", "base", "a")).encode() + b"<!-- \xff -->")
    with pytest.raises(InputError, match="not UTF-8 text"):
        Robot.from_urdf(str(path), tip_link="a")
    path.write_text(_robot(*TWO_LINK, _joint("j", "base", "a")), encoding="utf-8")
    monkeypatch.setattr(urdf, "MAX_URDF_BYTES", 100)
    with pytest.raises(InputError, match="bytes; a URDF is at most 100 bytes"):
        Robot.from_urdf(str(path), tip_link="a")
    with pytest.raises(InputError, match="no such URDF"):
        Robot.from_urdf(str(tmp_path / "none.urdf"), tip_link="a")


def test_an_unusual_but_valid_urdf_loads(tmp_path):
    """Comments, a processing instruction, non-ASCII names and an off-chain mimic finger."""
    text = ('<?xml version="1.0" encoding="UTF-8"?><!-- a comment --><?xml-stylesheet href="x"?>'
            + _robot(_link("bâse"), _link("ärm"), _link("finger"), _joint("schulter", "bâse", "ärm"),
                     _joint("f", "ärm", "finger", kind="prismatic",
                            extra='<axis xyz="1 0 0"/><mimic joint="schulter"/>')))
    path = tmp_path / "arm.urdf"
    path.write_text(text, encoding="utf-8")
    with pytest.warns(UserWarning, match="off the chain"):
        robot = Robot.from_urdf(str(path), tip_link="ärm")
    assert robot.n == 1


def test_a_fixed_joint_loop_through_the_base_is_refused_quickly(tmp_path):
    """Every link has one parent, but fixed joints close a loop through the base:
    a walk of the rigid body from the base never ends unless the loop is found
    first. Run in a subprocess, so that a hang fails the test instead of the suite."""
    path = tmp_path / "loop.urdf"
    path.write_text(_robot(_link("base"), _link("a"), _link("b"), _joint("j0", "base", "a", kind="fixed"),
                           _joint("j1", "base", "b"), _joint("j2", "a", "base", kind="fixed")), encoding="utf-8")
    code = textwrap.dedent(f"""
        from jdvs import urdf
        from jdvs.errors import InputError
        try:
            urdf.chain_arguments({str(path)!r}, tip_link="b", base_link="base")
        except InputError as exc:
            print(exc)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "joints ['j0', 'j2'] form a loop through links" in out.stdout, out.stdout + out.stderr


def test_a_bad_urdf_through_the_cli_is_one_line(tmp_path, capsys):
    (tmp_path / "arm.urdf").write_text(LAUGHS, encoding="utf-8")
    (tmp_path / "arm.toml").write_text('[robot]\nurdf = "arm.urdf"\ntip_link = "a"\n', encoding="utf-8")
    code, err = _cli(["sweep", "--config", str(tmp_path / "arm.toml"), "--out", str(tmp_path / "o")], capsys)
    _refused(code, err, f"{tmp_path / 'arm.urdf'}: has a <!DOCTYPE>")


# ---------------------------------------------------------------------------
# URDF paths are written relative to the file that holds them.

def test_urdf_paths_stay_true_from_any_folder(tmp_path, monkeypatch, capsys):
    arm = tmp_path / "arms" / "arm.urdf"
    arm.parent.mkdir()
    arm.write_text(_robot(*TWO_LINK, _joint("j", "base", "a")), encoding="utf-8")
    cfg_dir = tmp_path / "cfgs"
    cfg_dir.mkdir()
    (cfg_dir / "arm.toml").write_text('[robot]\nurdf = "../arms/arm.urdf"\ntip_link = "a"\n')
    monkeypatch.chdir(tmp_path / "arms")  # not the config's folder
    c = cfgmod.load(str(cfg_dir / "arm.toml"))
    assert os.path.samefile(c.robot.urdf, arm)
    # jdvs config prints it relative to the config's folder: the text is valid saved there
    assert cli.main(["config", "--config", str(cfg_dir / "arm.toml"), "--changed"]) == 0
    printed = capsys.readouterr().out
    assert 'urdf = "../arms/arm.urdf"' in printed
    # save() and echo() in another folder: relative to that folder, loading back to the same file
    out = tmp_path / "results" / "deep"
    cfgmod.save(c, str(out / "saved.toml"))
    assert os.path.samefile(cfgmod.load(str(out / "saved.toml")).robot.urdf, arm)
    assert cfgmod.echo(c, str(out))["robot"]["urdf"] == os.path.join("..", "..", "arms", "arm.urdf")
    # a shipped URDF keeps its package name everywhere
    shipped = cfgmod.load("urdf_example")
    assert shipped.robot.urdf == "jdvs:data/panda.urdf"
    assert os.path.isfile(cfgmod.urdf_file(shipped.robot.urdf))
    assert cfgmod.echo(shipped, str(out))["robot"]["urdf"] == "jdvs:data/panda.urdf"
    with pytest.raises(InputError, match="inside jdvs"):
        cfgmod.urdf_file("jdvs:../../etc/passwd")


def test_shipped_configs_are_found_by_name_from_any_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    names = cfgmod.shipped_configs()
    assert {"paper", "tune", "panda", "urdf_example"} <= set(names)
    assert cfgmod.load("paper") == cfgmod.load("paper.toml")
    assert cli.main(["config", "--show", "paper"]) == 0
    shown = capsys.readouterr().out
    with open(names["paper"], encoding="utf-8") as fh:
        assert shown == fh.read()  # the file itself, comments included


# ---------------------------------------------------------------------------
# Resume files: their schema and their hashes.

def _fresh(c=None) -> dict:
    c = c or cfgmod.Config()
    return dict(format=stream.FORMAT, config_sha256=stream.config_hash(c, ["circle"]),
                code_version=stream.code_version(), members=4, chunk_size=2, chunks=2,
                done=[])


MANIFEST_CASES = [
    ("truncated", lambda f: json.dumps(dict(f, done=[0]))[:40], "the manifest is not valid JSON"),
    ("not UTF-8", lambda f: b"\xff\xfe{}", "the manifest is not valid JSON"),
    ("a list", lambda f: "[1, 2]", "the manifest is not a JSON object"),
    ("no done", lambda f: json.dumps({k: v for k, v in f.items() if k != "done"}), "has no 'done'"),
    ("done a string", lambda f: json.dumps(dict(f, done="0")), "'done' is str, not list"),
    ("members a string", lambda f: json.dumps(dict(f, members="4")), "'members' is str, not int"),
    ("done out of range", lambda f: json.dumps(dict(f, done=[0, 7])), "not chunk numbers 0 .. 1"),
    ("another config", lambda f: json.dumps(dict(f, config_sha256="0" * 64)), "another config"),
    ("another code", lambda f: json.dumps(dict(f, code_version="0.0+x")), "another jdvs code version"),
]


@pytest.mark.parametrize("make, expected", [c[1:] for c in MANIFEST_CASES], ids=[c[0] for c in MANIFEST_CASES])
def test_a_bad_manifest_is_refused_naming_it(tmp_path, make, expected):
    fresh = _fresh()
    data = make(fresh)
    path = tmp_path / stream.MANIFEST
    (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
    with pytest.raises(InputError) as err:
        stream.resume_manifest(str(tmp_path), fresh)
    assert str(path) in str(err.value) and expected in str(err.value), str(err.value)


def _urdf_config(folder, text: str) -> cfgmod.Config:
    (folder / "arm.urdf").write_text(text, encoding="utf-8")
    (folder / "arm.toml").write_text('[robot]\nurdf = "arm.urdf"\ntip_link = "a"\n')
    return cfgmod.load(str(folder / "arm.toml"))


def test_resume_hashes_the_urdf_content_not_its_path(tmp_path, monkeypatch):
    text = _robot(*TWO_LINK, _joint("j", "base", "a"))
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    here, there = _urdf_config(a, text), _urdf_config(b, text)
    assert here.robot.urdf != there.robot.urdf
    assert stream.config_hash(here) == stream.config_hash(there)  # same arm, another folder
    monkeypatch.chdir(b)
    assert stream.config_hash(cfgmod.load("../a/arm.toml")) == stream.config_hash(here)  # another cwd
    # a manifest written for the arm resumes from the other folder, and not after an edit
    (a / stream.MANIFEST).write_text(json.dumps(_fresh(here)))
    assert stream.resume_manifest(str(a), _fresh(there))["done"] == []
    (a / "arm.urdf").write_text(text.replace('mass value="1.0"', 'mass value="1.5"', 1))
    with pytest.raises(InputError, match="was written for another config"):
        stream.resume_manifest(str(a), _fresh(cfgmod.load(str(a / "arm.toml"))))


def test_code_version_hashes_the_data_files(tmp_path, monkeypatch):
    import jdvs

    pkg = tmp_path / "jdvs"
    (pkg / "data").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "data" / "arm.urdf").write_text("<robot/>")
    from jdvs import provenance

    monkeypatch.setattr(jdvs, "__file__", str(pkg / "__init__.py"))
    before = stream.code_version()
    (pkg / "data" / "arm.urdf").write_text("<robot name='edited'/>")
    provenance._code_version.cache_clear()  # one hash per process: the code does not change in one
    assert stream.code_version() != before


CHECKPOINT_CASES = [
    ("truncated", lambda g: json.dumps(g)[:30], "the tune checkpoint is not valid JSON"),
    ("no runs", lambda g: json.dumps({k: v for k, v in g.items() if k != "runs"}), "has no 'runs'"),
    ("cost a list", lambda g: json.dumps(dict(g, cost=[])), "'cost' is list, not dict"),
    ("another config", lambda g: json.dumps(dict(g, config_sha256="0" * 64)), "another config"),
    ("an incomplete run", lambda g: json.dumps(dict(g, runs={"cmaes/0": {"x": [0.0]}})),
     "run 'cmaes/0' of the tune checkpoint is incomplete"),
]


@pytest.mark.parametrize("make, expected", [c[1:] for c in CHECKPOINT_CASES],
                         ids=[c[0] for c in CHECKPOINT_CASES])
def test_a_bad_tune_checkpoint_is_refused_naming_it(tmp_path, make, expected):
    from jdvs.tune import job

    c = cfgmod.Config()
    good = dict(config_sha256=stream.config_hash(c), code_version=stream.code_version(),
                config=cfgmod.to_dict(c), cost={}, runs={})
    path = tmp_path / "checkpoint.json"
    path.write_text(json.dumps(good))
    assert job._load_checkpoint(str(path), c, resume=True) == ({}, {})
    path.write_text(make(good))
    with pytest.raises(InputError) as err:
        job._load_checkpoint(str(path), c, resume=True)
    assert str(path) in str(err.value) and expected in str(err.value), str(err.value)


# ---------------------------------------------------------------------------
# Fuzz: the loaders return or raise InputError, whatever they are given.

hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies

_KEYS = {name: [f.name for f in dataclasses.fields(cls)] + ["nokey"]
         for name, cls in cfgmod._SECTION_TYPES.items()}
_SCALARS = (st.integers(-2 ** 70, 2 ** 70) | st.floats(allow_nan=True, allow_infinity=True)
            | st.booleans() | st.text(max_size=20) | st.sampled_from(["circle", "DM^-2", "rk4", "paper_3r"]))
_VALUES = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4), max_leaves=8)
_SECTIONS = st.sampled_from(sorted(_KEYS) + ["extra"]).flatmap(
    lambda s: st.tuples(st.just(s), st.dictionaries(st.sampled_from(_KEYS.get(s, ["x"])), _VALUES,
                                                    max_size=4)))


@hypothesis.settings(max_examples=200, deadline=None, derandomize=True)
@hypothesis.given(st.lists(_SECTIONS, max_size=4))
def test_fuzz_config_loader(sections):
    data = {name: table for name, table in sections}
    try:
        cfgmod.from_dict(data)
    except cfgmod.ConfigError as exc:
        assert "\n" not in str(exc)


_NUM = st.sampled_from(["0", "1", "-1", "0.5", "1e308", "1e-308", "nan", "inf", "x", "", "1 2", "0 0 1"])
_LINKS = st.sampled_from(["base", "a", "b", "c"])
_JOINT_TYPES = st.sampled_from(["revolute", "continuous", "prismatic", "fixed", "floating", "ball", ""])


@st.composite
def _urdf_text(draw) -> str:
    parts = []
    for name in draw(st.lists(_LINKS, max_size=5)):
        inertia = " ".join(f'{k}="{draw(_NUM)}"' for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"))
        parts.append(f'<link name="{name}"><inertial><mass value="{draw(_NUM)}"/>'
                     f"<inertia {inertia}/></inertial></link>" if draw(st.booleans())
                     else f'<link name="{name}"/>')
    for i in range(draw(st.integers(0, 5))):
        extra = "".join(draw(st.lists(st.sampled_from([
            f'<axis xyz="{draw(_NUM)} {draw(_NUM)} {draw(_NUM)}"/>',
            f'<origin xyz="0 0 {draw(_NUM)}" rpy="{draw(_NUM)} 0 0"/>',
            f'<limit lower="{draw(_NUM)}" upper="{draw(_NUM)}" effort="{draw(_NUM)}"/>',
            '<mimic joint="j0"/>']), max_size=3)))
        parts.append(f'<joint name="j{i}" type="{draw(_JOINT_TYPES)}"><parent link="{draw(_LINKS)}"/>'
                     f'<child link="{draw(_LINKS)}"/>{extra}</joint>')
    return _robot(*parts) if draw(st.booleans()) or not parts else "".join(parts)


@hypothesis.settings(max_examples=150, deadline=None, derandomize=True,
                     suppress_health_check=[hypothesis.HealthCheck.function_scoped_fixture])
@hypothesis.given(_urdf_text(), _LINKS, st.sampled_from([None, "base", "a"]))
def test_fuzz_urdf_loader(tmp_path, text, tip, base):
    import warnings

    path = tmp_path / "fuzz.urdf"
    path.write_text(text, encoding="utf-8")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # off-chain subtrees are dropped with a warning
        try:
            args = urdf.chain_arguments(str(path), tip_link=tip, base_link=base)
        except InputError as exc:
            assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc)
            return
    assert len(args["joint_names"]) >= 1


# ---------------------------------------------------------------------------
# A stalled step is reported, not waited on in silence.

def test_a_stall_is_reported_with_the_stacks(monkeypatch):
    import io
    import time

    from jdvs import watchdog

    out = io.StringIO()
    with watchdog.stall_report("chunk 3", after_s=0.05, stream=out):
        time.sleep(0.3)
    text = out.getvalue()
    assert text.startswith("jdvs: chunk 3 has run") and "--resume" in text
    quiet = io.StringIO()
    with watchdog.stall_report("chunk 4", after_s=5.0, stream=quiet):
        pass  # done long before the wait: no report
    assert quiet.getvalue() == ""
    monkeypatch.setenv("JDVS_STALL_S", "soon")
    with pytest.raises(InputError, match="JDVS_STALL_S = 'soon'"):
        watchdog.stall_seconds()
    monkeypatch.setenv("JDVS_STALL_S", "0")
    assert watchdog.stall_seconds() == 0.0
