"""The README's ``lurie-cert`` commands run, in order, and exit as the README says.

The commands are parsed from README.md, never copied here, so the README can
be rewritten freely under this convention:

* Every fenced code block whose language is ``sh``, ``shell``, ``bash`` or
  ``console`` is scanned (``toml``, ``python`` and unlabelled blocks are not).
* In it, a line (a leading ``$ `` prompt dropped, ``\\`` continuations
  joined; in a ``console`` block only the ``$ `` lines, the rest being
  output) is split on ``&&``, ``;``, ``||`` and ``|``; each part whose
  program is ``lurie-cert`` (bare, or a path such as
  ``.venv/bin/lurie-cert``; after any ``VAR=value`` prefixes, which it
  gets) is run, and ``> FILE`` writes its stdout to FILE.  Everything else
  (``python3 -m venv``, ``pip install``, ``openssl``, ``pytest``) is not.
* The commands run in README order in one temporary directory that holds a
  copy of ``examples/`` (with ``examples/suite/``), so a file one command writes (``--out K.npz``) is
  the file a later command reads.  ``lurie-cert`` is the one next to the
  current interpreter (its venv's ``bin`` goes first on ``PATH``), with one
  BLAS thread and ``LURIE_CERT_QUICK=1`` (``lurie-cert example paper`` then
  uses its reduced grids and says so in the report).
* A command must exit 0, unless its trailing comment says ``exit N`` or
  ``exits N``, or its block is followed directly by an indented output
  block that starts with ``NOT CERTIFIED`` or ``REFUSED`` (then 1).  A
  command with ``--json`` must print exactly one JSON object with
  ``status`` and ``reason``; a trailing comment ``rate: NUMBER`` must match
  its JSON ``rate`` to 1e-9.  No command may print a traceback.
* An input file that no earlier command writes is made by :data:`FIXTURES`
  (keyed by file name: states files, the recover model and samples, an ONNX
  MLP, a certificate document, an Ed25519 key pair).  A command that reads
  a file nobody makes fails, naming the file: the README then names a file
  it never says how to make.
* :data:`KNOWN_ISSUES` lists commands (by their text, comment dropped) that
  the README gets wrong today, each with the reason; they are strict
  ``xfail``: once the README is fixed the test says so, and the entry goes.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
SHELL_LANGS = {"sh", "shell", "bash", "console"}
OUTPUT_OPTIONS = {"--out", "--output", "--report"}
INPUT_SUFFIXES = (".npz", ".npy", ".csv", ".toml", ".json", ".onnx", ".pem", ".mat")
TIMEOUT = 180  # seconds per command; the whole file takes well under a minute on one core


# --------------------------------------------------------------------------
# parsing
# --------------------------------------------------------------------------

def parse_commands(text: str) -> list[dict]:
    """The ``lurie-cert`` commands of the shell blocks of ``text`` (see the module docstring)."""
    lines = text.splitlines()
    out = []
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)(```+|~~~+)\s*([\w+-]*)", lines[i])
        if not m:
            i += 1
            continue
        indent, fence, lang = m.group(1), m.group(2), m.group(3).lower()
        j = i + 1
        while j < len(lines) and not lines[j].strip().startswith(fence):
            j += 1
        body = [(k + 1, lines[k][len(indent):] if lines[k].startswith(indent) else lines[k].lstrip())
                for k in range(i + 1, j)]
        if lang in SHELL_LANGS:
            if lang == "console":
                body = [(k, line) for k, line in body if line.startswith("$ ")]
            block = _block_commands(body)
            if block and _followed_by_refusal(lines, j + 1):
                block[-1]["expect"] = 1 if block[-1]["expect"] is None else block[-1]["expect"]
            out.extend(block)
        i = j + 1
    for c in out:
        c["expect"] = 0 if c["expect"] is None else c["expect"]
    return out


def _block_commands(body):
    cmds = []
    joined, start = "", None
    for lineno, raw in body:
        line = raw.rstrip()
        if start is None:
            start = lineno
        if line.endswith("\\"):
            joined += line[:-1] + " "
            continue
        joined += line
        cmds.extend(_line_commands(joined.strip(), start))
        joined, start = "", None
    return cmds


def _line_commands(line, lineno):
    if line.startswith("$ "):
        line = line[2:]
    if not line or line.startswith("#"):
        return []
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split, lexer.commenters = True, "#"
    try:
        tokens = list(lexer)
    except ValueError:
        return []
    comment = line.split(" #", 1)[1] if " #" in line else ""
    parts, cur = [], []
    for t in tokens:
        if t in ("&&", ";", "||", "|", "&"):
            parts.append(cur)
            cur = []
        else:
            cur.append(t)
    parts.append(cur)
    cmds = []
    for part in parts:
        env = {}
        while part and re.match(r"^[A-Za-z_]\w*=", part[0]):  # VAR=value lurie-cert ...
            k, _, v = part.pop(0).partition("=")
            env[k] = v
        if not part or Path(part[0]).name != "lurie-cert":
            continue
        argv, stdout_to = [], None
        it = iter(part[1:])
        for t in it:
            if t in (">", ">>"):
                stdout_to = next(it, None)  # lurie-cert ... --json > CERT.json
            else:
                argv.append(t)
        m = re.search(r"\bexits? (\d)\b", comment)
        rate = re.search(r"\brate:\s*([0-9.eE+-]+)", comment)
        cmds.append({"argv": argv, "line": lineno, "expect": int(m.group(1)) if m else None,
                     "rate": float(rate.group(1)) if rate else None, "env": env, "stdout_to": stdout_to,
                     "text": "lurie-cert " + " ".join(argv)})
    return cmds


def _followed_by_refusal(lines, k):
    while k < len(lines) and not lines[k].strip():
        k += 1
    return k < len(lines) and lines[k].startswith("    ") and \
        lines[k].strip().startswith(("NOT CERTIFIED", "REFUSED"))


# --------------------------------------------------------------------------
# fixtures: input files the README names but does not make
# --------------------------------------------------------------------------

def _states(path: Path, workdir: Path) -> None:
    X = np.random.default_rng(0).uniform(-200, 200, (200, 2))  # the seed's box (examples/paper.toml)
    if path.suffix == ".csv":
        np.savetxt(path, X, delimiter=",")
    else:
        np.save(path, X)


def _copy(name):
    def make(path: Path, workdir: Path) -> None:
        shutil.copy(workdir / "examples" / name, path)
    return make


def _onnx_mlp(path: Path, workdir: Path) -> None:
    """examples/converse_mlp.npz (a ReLU MLP fitted to the seed MPC) as an ONNX graph."""
    import onnx  # the 'export' extra, installed by 'test'
    from onnx import TensorProto, helper, numpy_helper

    d = np.load(workdir / "examples" / "converse_mlp.npz")
    n_layers = len([k for k in d.files if k.startswith("W")])
    inits, nodes, x = [], [], "x"
    for k in range(n_layers):
        inits += [numpy_helper.from_array(d[f"W{k}"].astype(np.float64), f"W{k}"),
                  numpy_helper.from_array(d[f"b{k}"].astype(np.float64), f"b{k}")]
        nodes.append(helper.make_node("Gemm", [x, f"W{k}", f"b{k}"], [f"a{k}"], transB=1))
        x = f"a{k}"
        if k < n_layers - 1:
            nodes.append(helper.make_node("Relu", [x], [f"h{k}"]))
            x = f"h{k}"
    nodes.append(helper.make_node("Identity", [x], ["u"]))
    graph = helper.make_graph(nodes, "mlp", [helper.make_tensor_value_info("x", TensorProto.DOUBLE, [None, 2])],
                              [helper.make_tensor_value_info("u", TensorProto.DOUBLE, [None, 1])], inits)
    onnx.save(helper.make_model(graph), str(path))


def _certificate(path: Path, workdir: Path) -> None:
    r = _run(["certify", "examples/paper.toml", "--json"], workdir)
    assert r.returncode == 0, r.stderr
    path.write_text(r.stdout)


def _keys(path: Path, workdir: Path) -> None:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    (workdir / "KEY.pem").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                        serialization.PrivateFormat.PKCS8,
                                                        serialization.NoEncryption()))
    (workdir / "KEY.pub.pem").write_bytes(key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))


#: File name -> maker(path, workdir), for inputs that no README command writes.
FIXTURES = {
    "X.npy": _states, "X.csv": _states, "states.npy": _states, "states.csv": _states,
    "MODEL.toml": _copy("converse_seed.toml"), "XU.csv": _copy("converse_seed_samples.csv"),
    "MLP.onnx": _onnx_mlp, "CERT.json": _certificate, "KEY.pem": _keys, "KEY.pub.pem": _keys,
}


# --------------------------------------------------------------------------
# running
# --------------------------------------------------------------------------

def _program() -> list[str]:
    exe = Path(sys.executable).parent / "lurie-cert"
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", "import sys; from lurie_cert.cli import main; sys.exit(main())"]


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", LURIE_CERT_QUICK="1")
    return env


def _run(argv, workdir, env=None):
    return subprocess.run([*_program(), *argv], cwd=workdir, env={**_env(), **(env or {})}, capture_output=True,
                          text=True, timeout=TIMEOUT)


def _inputs(argv):
    """File names among the arguments that the command reads (not the values of output options)."""
    names, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a.startswith("--"):
            opt, eq, val = a.partition("=")
            if opt in OUTPUT_OPTIONS:
                skip = not eq
                continue
            if not eq:
                continue
            a = val
        if a.endswith(INPUT_SUFFIXES):
            names.append(a)
    return names


#: README commands that fail today (text without the comment -> why); strict xfail, see the docstring.
KNOWN_ISSUES: dict[str, str] = {}

COMMANDS = parse_commands(README.read_text(encoding="utf-8"))
PARAMS = [pytest.param(c, id=f"README:{c['line']}:{' '.join(c['argv'][:2])}",
                       marks=[pytest.mark.xfail(strict=True, reason=KNOWN_ISSUES[c["text"]])]
                       if c["text"] in KNOWN_ISSUES else [])
          for c in COMMANDS]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    shutil.copytree(ROOT / "examples", d / "examples")  # the suite's problem files too (172 kB)
    return d


def test_the_readme_has_commands_to_run():
    assert COMMANDS, "no `lurie-cert` line in a sh/shell/bash/console block of README.md"
    assert all(c["argv"] for c in COMMANDS)


def test_the_parser_follows_the_convention():
    text = "\n".join([
        "```sh", "python3 -m venv .venv && .venv/bin/lurie-cert condense a.toml --json   # note",
        "$ lurie-cert certify a.toml \\", "    --gain 0     # exits 1", "```",
        "```toml", "lurie-cert not-a-command", "```",
        "```sh", "lurie-cert certify b.toml", "```", "", "    NOT CERTIFIED: because",
        "```sh", "lurie-cert certify c.toml --json  # the same rate: 0.5", "```",
        "```console", "$ lurie-cert verify d.npz", "lurie-cert verify: output, not a command", "```"])
    cmds = parse_commands(text)
    assert [c["argv"] for c in cmds] == [["condense", "a.toml", "--json"], ["certify", "a.toml", "--gain", "0"],
                                         ["certify", "b.toml"], ["certify", "c.toml", "--json"], ["verify", "d.npz"]]
    assert [c["expect"] for c in cmds] == [0, 1, 1, 0, 0]
    assert cmds[3]["rate"] == 0.5
    cmds = parse_commands("```sh\nX=1 lurie-cert certify a.toml --json > CERT.json && lurie-cert verify CERT.json"
                          " | head -3\n```")
    assert [(c["argv"], c["env"], c["stdout_to"]) for c in cmds] == [
        (["certify", "a.toml", "--json"], {"X": "1"}, "CERT.json"), (["verify", "CERT.json"], {}, None)]
    assert _inputs(["build", "p.toml", "--out", "N.npz", "--report=r.csv", "--states", "X.npy"]) == \
        ["p.toml", "X.npy"]


@pytest.mark.parametrize("cmd", PARAMS)
def test_readme_command(cmd, workdir):
    for name in _inputs(cmd["argv"]):
        path = workdir / name
        if not path.exists():
            assert Path(name).name in FIXTURES, (
                f"README.md line {cmd['line']}: `{cmd['text']}` reads {name}, which no earlier README "
                "command writes and tests/test_readme.py has no fixture for")
            FIXTURES[Path(name).name](path, workdir)
    r = _run(cmd["argv"], workdir, cmd["env"])
    if cmd["stdout_to"]:
        (workdir / cmd["stdout_to"]).write_text(r.stdout)
    where = f"README.md line {cmd['line']}: `{cmd['text']}`"
    assert "Traceback" not in r.stderr, f"{where}\n{r.stderr}"
    assert r.returncode == cmd["expect"], f"{where}: exit {r.returncode}, README says {cmd['expect']}\n{r.stderr}"
    if "--json" in cmd["argv"]:
        data = json.loads(r.stdout)
        assert isinstance(data, dict) and r.stdout.strip().count("\n") == 0, where
        assert "status" in data and "reason" in data, where
        if cmd["rate"] is not None:
            assert data["rate"] == pytest.approx(cmd["rate"], abs=1e-9), where
