"""Bad command-line input: each command exits with code 2 and one line on stderr naming the bad
flag, file or field, before doing any work (no Zenoh session is needed to refuse) and writing nothing."""

from __future__ import annotations

import hashlib
import io
import random
import shutil

import pytest
from mcap.reader import SeekingReader

from forked_cli import ForkedCli
from helpers import REPO

SCENARIO = str(REPO / "deploy/scenarios/one-obstacle.json")
GOLDEN = REPO / "recordings/paper-11.mcap"
STACK = REPO / "deploy/stacks/control.yaml"
OFFLINE = ("--no-multicast",)
LISTEN = ("--listen", "tcp/127.0.0.1:0")


@pytest.fixture(scope="module")
def cli():
    """The CLI forked from one interpreter with its imports done (``tests/forked_cli.py``): a hundred
    refused commands, each a process of its own, without a hundred interpreter starts."""
    server = ForkedCli()
    yield server
    server.close()


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory):
    """A folder of broken input files, apart from the test's own (which must stay empty)."""
    folder = tmp_path_factory.mktemp("bad-inputs")
    golden = GOLDEN.read_bytes()
    (folder / "random.mcap").write_bytes(random.Random(0).randbytes(2000))
    chunk = SeekingReader(io.BytesIO(golden)).get_summary().chunk_indexes[0]
    (folder / "truncated.mcap").write_bytes(golden[:chunk.chunk_start_offset + chunk.chunk_length // 2])  # in chunk 1
    (folder / "short.mcap").write_bytes(golden[:3])
    end = chunk.chunk_start_offset + chunk.chunk_length
    begin = end - chunk.compressed_size // 3
    inverted = bytes(b ^ 0xFF for b in golden[begin:end])  # the first chunk's compressed tail: zstd refuses it
    (folder / "corrupt.mcap").write_bytes(golden[:begin] + inverted + golden[end:])
    (folder / "not-mcap.json").write_text('{"episodes": []}\n')
    (folder / "not-json.txt").write_text("episodes: none\n")
    (folder / "syntax.yaml").write_text("name: broken\n  summary: indented\n")
    (folder / "schema.yaml").write_text(STACK.read_text().replace("    reads: [diag/ping]\n",
                                                                  "    reads: [diag/ping]\n    bogus: 1\n"))
    (folder / "binary.yaml").write_bytes(b"\xff\xfe\x00")
    return folder


CERTS = [
    (["certs", "make", "--out", "{tmp}/certs", "--days", "0"], "--days: must be in 1-36500, got 0"),
    (["certs", "make", "--out", "{tmp}/certs", "--days", "99999999"], "--days: must be in 1-36500, got 99999999"),
    (["certs", "make", "--out", "{tmp}/certs", "--days", "x"], "argument --days: invalid int value: 'x'"),
    (["certs", "make", "--out", "{tmp}/certs", "--host", "a b"],
     "--host: 'a b' is neither an IP address nor a DNS name"),
    (["certs", "make", "--out", "{tmp}/certs", "--host", "router..lan"], "--host: 'router..lan' is neither"),
    (["certs", "make", "--out", "{tmp}/certs", "--name", "a/b"], "--name: 'a/b' is not a valid key segment"),
    (["certs", "make", "--out", "{in}/not-json.txt/certs"], "--out: {in}/not-json.txt is not a directory"),
    (["certs", "make", "--out", "{tmp}/certs", "--acl", "{in}/syntax.yaml"],
     "--acl: {in}/syntax.yaml is not valid YAML: line 2, column 10: mapping values are not allowed here"),
    (["certs", "make", "--out", "{tmp}/certs", "--acl", "{tmp}/missing.yaml"], "--acl: cannot read {tmp}/missing.yaml"),
    (["certs", "renew", "--out", "{tmp}/certs"], "argument action: invalid choice: 'renew'"),
    (["certs", "make"], "--out: socnav certs make needs the directory to write"),
    (["certs", "check"], "DIR: socnav certs check needs the directory to check"),
    (["certs", "check", "{tmp}/none"], "DIR: {tmp}/none is not a directory"),
]

DEMOS = [
    (["demos-from-recordings", "{tmp}/missing.mcap", "--out", "{tmp}/d.npz"],
     "{tmp}/missing.mcap: not a readable recording"),
    (["demos-from-recordings", "{in}/not-mcap.json", "--out", "{tmp}/d.npz"],
     "{in}/not-mcap.json: not a readable recording (InvalidMagic"),
    (["demos-from-recordings", "{in}/random.mcap", "--out", "{tmp}/d.npz"],
     "{in}/random.mcap: not a readable recording"),
    (["demos-from-recordings", "{in}/truncated.mcap", "--out", "{tmp}/d.npz"],
     "{in}/truncated.mcap: not a readable recording"),
    (["demos-from-recordings", "{in}/corrupt.mcap", "--out", "{tmp}/d.npz"],
     "{in}/corrupt.mcap: not a readable recording"),
    (["demos-from-recordings", str(GOLDEN), "--out", "{tmp}/d.npz", "--robot", "a b"],
     "--robot: 'a b' is not a valid key"),
    (["demos-from-recordings", str(GOLDEN), "--out", "{tmp}"], "--out: {tmp} is a directory, not a file"),
    (["demos-from-recordings", str(GOLDEN), "--out", "{in}/not-json.txt/d.npz"],
     "--out: {in}/not-json.txt is not a directory"),
    (["demos-from-recordings", str(GOLDEN), "--out", "{tmp}/d.npz", "--outcome", "success", "--all-outcomes"],
     "--outcome and --all-outcomes exclude each other"),
]

EVALUATE_GLOBAL = [
    (["evaluate-global", "--scenarios", "{tmp}/missing.json", "--planner", "straight", "--out", "{tmp}/r.json"],
     "{tmp}/missing.json: cannot read"),
    (["evaluate-global", "--scenarios", "{in}/not-json.txt", "--planner", "straight", "--out", "{tmp}/r.json"],
     "{in}/not-json.txt: invalid JSON"),
    (["evaluate-global", "--scenarios", SCENARIO, "--planner", "cnp", "--cnp-weights", "{tmp}/missing.pt",
      "--out", "{tmp}/r.json"], "--cnp-weights: {tmp}/missing.pt: no such checkpoint file"),
    (["evaluate-global", "--scenarios", SCENARIO, "--planner", "straight", "--ffnn-weights", "{tmp}/missing.pt",
      "--out", "{tmp}/r.json"], "--ffnn-weights: {tmp}/missing.pt: no such checkpoint file"),
    (["evaluate-global", "--scenarios", SCENARIO, "--planner", "cnp", "--cnp-weights", "{in}/not-mcap.json",
      "--out", "{tmp}/r.json"], "{in}/not-mcap.json: not a readable checkpoint"),
    (["evaluate-global", "--scenarios", SCENARIO, "--planner", "straight", "--figure-scenes", "-1",
      "--out", "{tmp}/r.json"],
     "--figure-scenes: must be >= 0 (0: no figure), got -1"),
    (["evaluate-global", "--scenarios", SCENARIO, "--planner", "straight", "--figure-scenes", "x",
      "--out", "{tmp}/r.json"],
     "argument --figure-scenes: invalid int value: 'x'"),
    (["evaluate-global", "--scenarios", SCENARIO, "--planner", "nope", "--out", "{tmp}/r.json"],
     "argument --planner: invalid choice: 'nope'"),
    (["evaluate-global", "--scenarios", SCENARIO, "--planner", "straight", "--out", "{tmp}/r.png"],
     "--out: {tmp}/r.png would be overwritten by the figure"),
    (["evaluate-global", "--scenarios", SCENARIO, "--planner", "straight", "--out", "{tmp}"],
     "--out: {tmp} is a directory, not a file"),
]

FUZZ = [
    (["fuzz", "--count", "0", *OFFLINE], "--count: must be at least 1, got 0"),
    (["fuzz", "--count", "2000000", *OFFLINE], "--count: must be at most 1,000,000 payloads per key, got 2,000,000"),
    (["fuzz", "--count", "many", *OFFLINE], "argument --count: invalid int value: 'many'"),
    (["fuzz", "--seed", "-1", *OFFLINE], "--seed: must be >= 0, got -1"),
    (["fuzz", "--linger", "nan", *OFFLINE], "--linger: must be >= 0 seconds, got nan"),
    (["fuzz", "--keys", "socnav/nope", *OFFLINE], "--keys: 'socnav/nope' is not one of socnav/robotino/state"),
    (["fuzz", "--keys", ",", *OFFLINE], "--keys: no key in ','"),
    (["fuzz", "--robot", "world", *OFFLINE], "--robot: 'world' is reserved"),
    (["fuzz", "--listen", "tcp/127.0.0.1:99999", *OFFLINE],
     "--listen: tcp/127.0.0.1:99999: the port must be a number in 0-65535, got '99999'"),
    (["fuzz", "--connect", "nope", *OFFLINE], "--connect: invalid value ['nope']: Endpoints must be of the form"),
]

MODELS = [
    (["models", "rebuild", "--only", "nope"], "argument --only: invalid choice: 'nope'"),
    (["models", "retrain"], "argument action: invalid choice: 'retrain'"),
    (["models"], "the following arguments are required: action"),
    (["models", "rebuild", "--set", "nope=1", "--work", "{tmp}/w", "--weights-root", "{tmp}/r"],
     "--set nope: not a training option of global"),
    (["models", "rebuild", "--only", "crowd", "--set", "phase_points=3", "--work", "{tmp}/w",
      "--weights-root", "{tmp}/r"],
     "--set phase_points: not a training option of crowd-local"),
    (["models", "rebuild", "--set", "steps=many", "--work", "{tmp}/w", "--weights-root", "{tmp}/r"],
     "--set steps: expected int like"),
    (["models", "rebuild", "--set", "seed=1", "--work", "{tmp}/w", "--weights-root", "{tmp}/r"],
     "--set seed: the seed is --seed"),
    (["models", "rebuild", "--set", "steps", "--work", "{tmp}/w"], "argument --set: 'steps': expected NAME=VALUE"),
    (["models", "rebuild", "--work", "{in}/not-json.txt", "--weights-root", "{tmp}/r"],
     "--work: {in}/not-json.txt is not a directory"),
    (["models", "rebuild", "--work", "{tmp}/w", "--weights-root", "{in}/not-json.txt/root"],
     "--weights-root: {in}/not-json.txt is not a directory"),
]

ROUTER = [
    (["router", *OFFLINE], "--listen: a router needs an endpoint to listen on"),
    (["router", "--listen", "nope", *OFFLINE], "--listen: invalid value ['nope']: Endpoints must be of the form"),
    (["router", "--listen", "tcp/127.0.0.1:99999", *OFFLINE],
     "--listen: tcp/127.0.0.1:99999: the port must be a number"),
    (["router", "--listen", "tcp/127.0.0.1", *OFFLINE], "--listen: tcp/127.0.0.1: expected tcp/HOST:PORT"),
    (["router", *LISTEN, "--mode", "peer", *OFFLINE], "--mode: a router runs in router mode, not 'peer'"),
    (["router", *LISTEN, "--mode", "hub", *OFFLINE], "argument --mode/-m: invalid choice: 'hub'"),
    (["router", *LISTEN, "--acl", "{in}/syntax.yaml", *OFFLINE], "--acl: {in}/syntax.yaml is not valid YAML: line 2"),
    (["router", *LISTEN, "--acl", "{in}/binary.yaml", *OFFLINE], "--acl: {in}/binary.yaml is not UTF-8 text"),
    (["router", *LISTEN, "--tls-ca", "{tmp}/ca.pem", *OFFLINE], "--tls-ca: {tmp}/ca.pem: no such file"),
]

STACKS = [
    (["stack", "check", "{in}/syntax.yaml"],
     "{in}/syntax.yaml: not valid YAML: line 2, column 10: mapping values are not allowed here"),
    (["stack", "check", "{in}/schema.yaml"], "{in}/schema.yaml: nodes.pong.bogus: Extra inputs are not permitted"),
    (["stack", "graph", "{in}/binary.yaml"], "{in}/binary.yaml: not UTF-8 text"),
    (["stack", "compose", "{in}/schema.yaml"], "{in}/schema.yaml: nodes.pong.bogus: Extra inputs are not permitted"),
    (["stack", "check", str(STACK), "--param", "nope=1"], f"{STACK}: params.nope: not a parameter of this stack"),
    (["launch", "{in}/syntax.yaml", "--logs", "{tmp}/logs"], "{in}/syntax.yaml: not valid YAML: line 2, column 10"),
    (["launch", "{in}/schema.yaml", "--logs", "{tmp}/logs"], "{in}/schema.yaml: nodes.pong.bogus: Extra inputs"),
    (["launch", "{in}/binary.yaml", "--logs", "{tmp}/logs"], "{in}/binary.yaml: not UTF-8 text"),
]

REPORT = [
    (["report", "{in}/not-json.txt", "--out", "{tmp}/report"], "{in}/not-json.txt: not a JSON results file"),
    (["report", "{in}/random.mcap", "--out", "{tmp}/report"], "{in}/random.mcap: not a JSON results file"),
    (["report", "{in}/not-mcap.json", "--out", "{tmp}/report"], "{in}/not-mcap.json: episodes: empty"),
    (["report", "{tmp}/missing.json", "--out", "{tmp}/report"], "{tmp}/missing.json: no such file"),
    (["report", "{in}/not-mcap.json", "--out", "{in}/not-json.txt/report"],
     "--out: {in}/not-json.txt is not a directory"),
]

RECORDINGS = [
    *[(["export", "--foxglove", f"{{in}}/{name}.mcap", "{tmp}/sub/out.mcap"],
       f"IN: {{in}}/{name}.mcap is not a readable MCAP file") for name in ("random", "truncated", "short", "corrupt")],
    (["export", "--foxglove", "{tmp}/missing.mcap", "{tmp}/out.mcap"], "IN: cannot read {tmp}/missing.mcap"),
    (["export", "--foxglove", str(GOLDEN), "{tmp}"], "OUT: {tmp} is a directory, not a file"),
    (["export", "--foxglove", str(GOLDEN), "{tmp}/out.mcap", "--robot", "world"], "--robot: 'world' is reserved"),
    (["replay", "{in}/random.mcap", *OFFLINE], "FILE: cannot read {in}/random.mcap: not a valid MCAP file"),
    (["replay", "{in}/truncated.mcap", *OFFLINE], "FILE: cannot read {in}/truncated.mcap: "),
    (["replay", "{in}/short.mcap", *OFFLINE], "FILE: cannot read {in}/short.mcap: not an MCAP file"),
    (["replay", "{in}/corrupt.mcap", *OFFLINE], "FILE: cannot read {in}/corrupt.mcap: "),
    (["replay", "{tmp}", *OFFLINE], "FILE: cannot read {tmp}: Is a directory"),
    (["replay", str(GOLDEN), "--await-timeout", "0", *OFFLINE],
     "--await-timeout: must be a positive number of seconds"),
    (["replay", str(GOLDEN), "--exclude", "", *OFFLINE], "--exclude: invalid key expression ''"),
]


@pytest.mark.parametrize("args, message", [
    (["sim", "--scenario", SCENARIO, "--dt", "0", *OFFLINE], "--dt: must be a positive number of seconds, got 0.0"),
    (["sim", "--scenario", SCENARIO, "--dt", "nan", *OFFLINE], "--dt: must be a positive number of seconds, got nan"),
    (["sim", "--scenario", SCENARIO, "--participants", "a b", *OFFLINE], "--participants: 'a b' is not a valid key segment"),
    (["sim", "--scenario", SCENARIO, "--answers", "cmd_vel,path", *OFFLINE],
     "--answers: unknown input 'path' (known: cmd_vel, world/pedestrians)"),
    (["replay", str(GOLDEN), "--rate", "0", *OFFLINE], "--rate: must be positive, got 0.0"),
    (["replay", str(GOLDEN), "--rate", "-1", *OFFLINE], "--rate: must be positive, got -1.0"),
    (["bus", "ping", "--interval", "-1", *OFFLINE], "--interval: the probes' spacing must be in [0, 10] s, got -1.0"),
    (["bus", "ping", "--interval", "inf", *OFFLINE], "--interval: the probes' spacing must be in [0, 10] s, got inf"),
    (["collect", "--count", "3", "--seed", "1", "--out", "{tmp}/d.npz"], "--family"),
    (["collect", "--family", "paper", "--seed", "1", "--out", "{tmp}/d.npz"], "--count"),
    (["demo", "--scenario", "{tmp}/missing.json", "--out", "{tmp}/demo"], "{tmp}/missing.json: cannot read"),
    (["collect", "--from-dataset", "zara01", "--keep-clear", "0", "0.05", "--out", "{tmp}/people.npz"],
     "--keep-clear HORIZON: must be a number > 0, got 0.0"),
    (["collect", "--from-dataset", "zara01", "--keep-clear", "1", "nan", "--out", "{tmp}/people.npz"],
     "--keep-clear MARGIN: must be a number >= 0, got nan"),
    (["collect", "--family", "crowd", "--count", "1", "--seed", "1", "--keep-clear", "1", "0.05", "--out",
      "{tmp}/crowd.npz"], "--keep-clear: only with --from-dataset"),
    (["train", "local", "--data", "{tmp}/missing.npz", "--out", "{tmp}/m.pt"], "{tmp}/missing.npz: no such file"),
    (["train", "local", "--data", "{tmp}/missing.npz", "--out", "{tmp}/m.pt", "--set", "hidden=8"],
     "--set hidden: expected tuple like (128, 128, 128), got 8"),
    *CERTS, *DEMOS, *EVALUATE_GLOBAL, *FUZZ, *MODELS, *ROUTER, *STACKS, *REPORT, *RECORDINGS,
])
def test_bad_input_exits_2_naming_the_flag(cli, tmp_path, bad_inputs, args, message):
    def filled(text: str) -> str:
        return text.replace("{tmp}", str(tmp_path)).replace("{in}", str(bad_inputs))

    result = cli.run(*map(filled, args), timeout=120)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and result.stderr.endswith("\n"), f"not one line: {result.stderr!r}"
    assert filled(message) in result.stderr
    assert "Traceback" not in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "a refused command must write nothing"


@pytest.mark.parametrize("same", ["{dir}/in.mcap", "{dir}/./in.mcap", "{dir}/link.mcap"])
def test_export_refuses_to_overwrite_its_input(cli, tmp_path, same):
    source = tmp_path / "in.mcap"
    shutil.copy(GOLDEN, source)
    (tmp_path / "link.mcap").symlink_to(source)
    before = hashlib.sha256(source.read_bytes()).hexdigest()
    result = cli.run("export", "--foxglove", str(source), same.replace("{dir}", str(tmp_path)), timeout=120)
    assert result.returncode == 2 and "OUT: must differ from IN" in result.stderr
    assert hashlib.sha256(source.read_bytes()).hexdigest() == before
