"""Bad inputs to the deployment commands (``vla0 serve``, ``PolicyClient``, ``vla0 export lerobot``,
``vla0 import-authors``), as a researcher really makes them: a table of input -> the one line the
user sees (exit 2 through the CLI, a UserError through Python), never a traceback, never a hang.

``vla0 serve`` must refuse every bad flag before it loads any weights (minutes on a real model):
its rows run with ``load_checkpoint`` replaced by a function that fails the test. The checkpoints
here are a ``vla0_config.json`` alone (nothing reads the weights before the refusal)."""

import re
import socket
from types import SimpleNamespace

import pytest
import torch
from conftest import make_policy_config

from vla0.cli import main
from vla0.errors import UserError
from vla0.serve.client import PolicyClient


@pytest.fixture
def folders(tmp_path):
    """A checkpoint (config only), a run folder and a LeRobot policy folder around one, a file."""
    for ckpt in ("ckpt", "run/checkpoints/last", "lerobot/vla0"):
        (tmp_path / ckpt).mkdir(parents=True)
        make_policy_config("tiny-model", horizon=2, dims=3, bins=20).save(tmp_path / ckpt)
    (tmp_path / "lerobot" / "config.json").write_text("{}")
    (tmp_path / "afile").write_text("x")
    (tmp_path / "binary").write_bytes(b"\xff\xfe\x00")
    (tmp_path / "two-lines").write_text("abc\ndef\n")
    return tmp_path


def _taken_port():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    return sock


SERVE = [
    ("binary token file", ["--token-file", "{d}/binary"], "--token-file {d}/binary is not a text file"),
    ("two-line token file", ["--token-file", "{d}/two-lines"],
     "the token (--token-file {d}/two-lines) holds a line break or another control character"),
    ("tab in token", ["--token", "a\tb"], "the token (--token) holds a line break or another control character"),
    ("empty token-file name", ["--token-file", ""], "--token-file needs the name of the file holding the token"),
    ("policy is a file", ["--policy", "{d}/afile"], "--policy {d}/afile is not a checkpoint folder (it is a file)"),
    ("policy is a run folder", ["--policy", "{d}/run"],
     "{d}/run is not a vla0 checkpoint: vla0_config.json is missing; it is a run folder: its last checkpoint is "
     "{d}/run/checkpoints/last"),
    ("policy is a LeRobot folder", ["--policy", "{d}/lerobot"],
     "{d}/lerobot is not a vla0 checkpoint: vla0_config.json is missing; it is a LeRobot policy folder: its vla0 "
     "checkpoint is {d}/lerobot/vla0"),
    ("unknown device", ["--device", "banana"], "--device 'banana' is not a torch device (cpu, cuda, cuda:1, mps, ...)"),
    ("cuda without a GPU", ["--device", "cuda"], "--device cuda: no CUDA GPU is available here (give --device cpu)"),
    ("port in use", ["--port", "{port}"], "cannot listen on 127.0.0.1:{port}: Address already in use"),
    ("foreign address", ["--host", "192.0.2.1", "--token", "t"], "cannot listen on 192.0.2.1:8000: "),
    ("bracketed IPv6 without a token", ["--host", "[2001:db8::1]"], "refusing to listen on 2001:db8::1 without a token"),
    ("bracketed foreign IPv6", ["--host", "[2001:db8::1]", "--token", "t"], "cannot listen on [2001:db8::1]:8000: "),
]  # fmt: skip


@pytest.mark.parametrize("flags, line", [r[1:] for r in SERVE], ids=[r[0] for r in SERVE])
def test_serve_refuses_bad_input_in_one_line_before_loading_weights(folders, flags, line, monkeypatch, capsys):
    if "cuda" in flags and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")

    def no_loading(*args, **kwargs):
        raise AssertionError("vla0 serve loaded the weights before refusing a bad flag")

    monkeypatch.setattr("vla0.cli.loading.load_checkpoint", no_loading)
    with _taken_port() as taken:
        fill = {"d": str(folders), "port": str(taken.getsockname()[1])}
        flags = [f.format(**fill) for f in flags]
        if "--policy" not in flags:
            flags = ["--policy", str(folders / "ckpt"), *flags]
        assert main(["serve", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vla0 serve: error: " + line.format(**fill)) and err.count("\n") == 1, err


CLIENT = [
    ("port not a number", "ws://127.0.0.1:abc", {}, "ws://127.0.0.1:abc is not a websocket address: Port could not be cast"),
    ("port out of range", "ws://127.0.0.1:99999", {}, "ws://127.0.0.1:99999 is not a websocket address: Port out of range"),
    ("IPv6 without brackets", "ws://::1:8000", {}, "(an IPv6 address goes in brackets: ws://[::1]:8000)"),
    ("timeout 0", "ws://127.0.0.1:9", {"timeout": 0}, "timeout must be a positive number of seconds, got 0"),
    ("negative timeout", "ws://127.0.0.1:9", {"timeout": -5}, "timeout must be a positive number of seconds, got -5"),
    ("timeout as text", "ws://127.0.0.1:9", {"timeout": "10"}, "timeout must be a positive number of seconds, got '10'"),
    ("connect_timeout 0", "ws://127.0.0.1:9", {"connect_timeout": 0},
     "connect_timeout must be a positive number of seconds, got 0"),
    ("connect_timeout NaN", "ws://127.0.0.1:9", {"connect_timeout": float("nan")},
     "connect_timeout must be a positive number of seconds, got nan"),
    ("token with a line break", "ws://127.0.0.1:9", {"token": "s3cret\n"},
     "the token holds a line break or another control character"),
    ("empty token", "ws://127.0.0.1:9", {"token": ""}, "the token is empty"),
]  # fmt: skip


@pytest.mark.parametrize("url, kwargs, line", [r[1:] for r in CLIENT], ids=[r[0] for r in CLIENT])
def test_client_refuses_bad_input_in_one_line_at_once(url, kwargs, line):
    with pytest.raises(UserError) as e:
        PolicyClient(url, **{"connect_timeout": 0.3, **kwargs})
    assert line in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert not str(e.value).startswith("cannot reach"), "the input was not checked: it tried to connect"


def test_server_url_and_token_lines():
    """The server's log line and ServerThread.url give an address a client accepts; a token no client
    could send is refused when the server is made."""
    from vla0.serve.server import PolicyServer, ServerThread, is_loopback, listen_host

    stub = SimpleNamespace(ensembler=SimpleNamespace(config=None), metadata={"cameras": ["image"]})
    assert ServerThread(PolicyServer(stub), host="::1", port=8000).url == "ws://[::1]:8000"
    assert listen_host("[::1]") == "::1" and is_loopback(listen_host("[::1]")) and listen_host("::1") == "::1"
    with pytest.raises(UserError, match="the token holds a line break or another control character"):
        PolicyServer(stub, token="abc\ndef")


EXPORT = [
    ("http server url", ["{d}/ckpt", "--out", "{d}/out", "--server-url", "http://gpu-box:8000"],
     "--server-url must start with ws:// or wss:// (a vla0 serve address), got 'http://gpu-box:8000'"),
    ("server url port", ["{d}/ckpt", "--out", "{d}/out", "--server-url", "ws://gpu-box:abc"],
     "--server-url ws://gpu-box:abc is not a websocket address: Port could not be cast"),
    ("server token with a line break", ["{d}/ckpt", "--out", "{d}/out", "--server-url", "ws://gpu-box:8000",
                                        "--server-token", "s3cret\n"],
     "--server-token holds a line break or another control character"),
    ("out inside the checkpoint", ["{d}/ckpt", "--out", "{d}/ckpt/lerobot"],
     "--out {d}/ckpt/lerobot is inside the checkpoint {d}/ckpt: choose a folder outside it"),
    ("out below a file", ["{d}/ckpt", "--out", "{d}/afile/out"], "--out {d}/afile/out: {d}/afile is a file, not a folder"),
    ("checkpoint is a file", ["{d}/afile", "--out", "{d}/out"],
     "the checkpoint {d}/afile is not a checkpoint folder (it is a file)"),
    ("checkpoint is a run folder", ["{d}/run", "--out", "{d}/out"],
     "{d}/run is not a vla0 checkpoint: vla0_config.json is missing; it is a run folder: its last checkpoint is "
     "{d}/run/checkpoints/last"),
    ("checkpoint is a LeRobot folder", ["{d}/lerobot", "--out", "{d}/out"],
     "{d}/lerobot is not a vla0 checkpoint: vla0_config.json is missing; it is a LeRobot policy folder: its vla0 "
     "checkpoint is {d}/lerobot/vla0"),
]  # fmt: skip


@pytest.mark.parametrize("args, line", [r[1:] for r in EXPORT], ids=[r[0] for r in EXPORT])
def test_export_refuses_bad_input_in_one_line(folders, args, line, capsys):
    d = str(folders)
    assert main(["export", "lerobot", *[a.format(d=d) for a in args]]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vla0 export: error: " + line.format(d=d)) and err.count("\n") == 1, err
    assert not (folders / "out").exists() and not (folders / "ckpt" / "lerobot").exists()


IMPORT = [
    ("out below a file", "{d}/afile/ckpt", "cannot create {d}/afile/ckpt: {d}/afile is a file, not a folder"),
    ("out inside model_last", "{d}/rel/model_last/ckpt",
     "--out {d}/rel/model_last/ckpt is inside the release's model_last/ ({d}/rel/model_last): choose a folder outside it"),
]  # fmt: skip


@pytest.mark.parametrize("out, line", [r[1:] for r in IMPORT], ids=[r[0] for r in IMPORT])
def test_import_authors_refuses_bad_out_in_one_line(tiny_model_dir, folders, out, line, capsys):
    from test_import_authors import make_release

    make_release(folders / "rel", tiny_model_dir)
    d = str(folders)
    before = sorted(p.name for p in (folders / "rel" / "model_last").iterdir())
    assert main(["import-authors", str(folders / "rel"), "--out", out.format(d=d)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vla0 import-authors: error: " + line.format(d=d)) and err.count("\n") == 1, err
    assert sorted(p.name for p in (folders / "rel" / "model_last").iterdir()) == before  # the release untouched
    assert not re.search(r"\.partial", " ".join(p.name for p in folders.rglob("*")))


@pytest.mark.slow  # a second export process importing LeRobot (~12 s)
def test_two_exports_into_one_out_never_write_into_each_other(folders, monkeypatch):
    """A second export (another process) finishing OUT while this one is half-way: it builds in a
    folder of its own, this one then refuses in one line and leaves no partial folder behind."""
    import subprocess
    import sys

    import lerobot_policy_vla0.export as export

    out, ckpt = folders / "out", folders / "ckpt"
    url = "ws://gpu-box:8000"
    real = export.make_vla0_pre_post_processors

    def the_other_export_meanwhile(config):
        code = "import sys; from lerobot_policy_vla0.export import export_checkpoint as e; e(*sys.argv[1:3], server_url=sys.argv[3])"
        subprocess.run([sys.executable, "-c", code, str(ckpt), str(out), url], check=True, capture_output=True)
        return real(config)

    monkeypatch.setattr(export, "make_vla0_pre_post_processors", the_other_export_meanwhile)
    with pytest.raises(UserError, match=f"^{re.escape(str(out))} was written by another export meanwhile; choose a new --out$"):
        export.export_checkpoint(ckpt, out, server_url=url, device="cpu")
    assert (out / "config.json").is_file() and any(p.name.startswith("policy_preprocessor") for p in out.iterdir())
    assert not [p.name for p in folders.iterdir() if "partial" in p.name]
