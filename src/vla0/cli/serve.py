"""``vla0 serve``: serve one checkpoint over a websocket (msgpack; see docs/serving.md).

  vla0 serve --policy runs/x/checkpoints/last                           # ws://127.0.0.1:8000, this machine only
  vla0 serve --policy CKPT --host 0.0.0.0 --token-file ~/.vla0-token     # for robots on the network

Robots and simulators connect with ``vla0.serve.client.PolicyClient`` (or ``vla0 eval ... --policy
ws://HOST:PORT``). Each connection is one episode with its own ensembling (the checkpoint's,
unless --ensemble / --execute-steps / --max-chunks override it) and, under --decode
speculative, its own previous chunk as the draft of the next (the actions are greedy's);
requests arriving together share one model call (up to --max-batch). What the server holds
is bounded: --max-connections connections (one more is refused with a reason, the others are
served on), --max-pending requests waiting for the model, --max-message-mb a message. GET
/healthz answers 200.

  vla0 serve --policy CKPT --protocol vla-eval --port 8000               # for allenai's vla-eval

--protocol vla-eval speaks vla-eval's own websocket protocol instead (docs/vla-eval.md): `vla-eval
run --config CONFIG --no-docker` then evaluates the checkpoint on its benchmarks. Each episode has
its own ensembling; episodes of concurrent shards share model calls (up to --max-batch); GET
/health answers 200. LIBERO's cameras (agentview, wrist) fill the checkpoint's image and
wrist_image unless --camera-map says otherwise; its state is turned into the LIBERO data's form
unless --state-form as-sent. vla-eval's protocol has no token: it is served on
a loopback address only.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vla0.errors import UserError, check_choice

PROTOCOLS = ("vla0", "vla-eval")
VLA0_ONLY = ("token", "token_file", "max_connections", "max_pending", "max_message_mb")  # flags of vla0's protocol


def add_parser(subparsers) -> None:
    from vla0.cli.eval_flags import add_decode_flags, add_ensemble_flags

    p = subparsers.add_parser(
        "serve",
        help="serve a checkpoint to robots and simulators over a websocket",
        description=__doc__.split("\n\n")[0].replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]).replace("``", ""),
    )
    p.add_argument("--policy", required=True, help="checkpoint folder")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default %(default)s; any other needs a token; IPv6 as ::1 or [::1])",
    )
    p.add_argument("--port", type=int, default=8000, help="TCP port (default %(default)s; 0 = any free port)")
    auth = p.add_mutually_exclusive_group()
    auth.add_argument(
        "--token", default=None, help="shared secret clients must send (visible in `ps`: prefer --token-file)"
    )
    auth.add_argument("--token-file", default=None, help="file holding the shared secret")
    p.add_argument(
        "--max-batch", type=int, default=8, help="requests served by one model call at most (default %(default)s)"
    )
    p.add_argument(
        "--max-connections",
        type=int,
        default=None,
        help="connections served at once; one more is refused (code 1013, try again later) and the "
        "others are served on (default 64, vla0.serve.server.MAX_CONNECTIONS)",
    )
    p.add_argument(
        "--max-pending",
        type=int,
        default=None,
        help="requests waiting for the model at most; past it a connection waits before its request "
        "is queued (default: twice --max-batch)",
    )
    p.add_argument(
        "--max-message-mb",
        type=float,
        default=None,
        help="the largest message read, in MiB; a larger one closes its connection (code 1009) "
        "(default: every camera at 1024x1024 as float64, plus 1 MiB)",
    )
    p.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="vla0",
        help="vla0 (vla0's own, docs/serving.md) or vla-eval (allenai's vla-eval, docs/vla-eval.md) "
        "(default %(default)s)",
    )
    p.add_argument(
        "--camera-map",
        default=None,
        help="with --protocol vla-eval: vla-eval's camera=the checkpoint's camera, comma-separated "
        "(default agentview=image,wrist=wrist_image,wrist=image2: LIBERO's)",
    )
    p.add_argument(
        "--state-form",
        default=None,
        help="with --protocol vla-eval: robosuite (vla-eval's LIBERO state turned into the LIBERO "
        "data's form) or as-sent (the benchmark's state untouched) (default robosuite)",
    )
    add_ensemble_flags(p)
    add_decode_flags(p)
    p.add_argument("--device", default=None, help="torch device (default cuda if available)")
    p.set_defaults(func=run)


def read_token(args) -> str | None:
    from vla0.serve.client import check_token

    if args.token_file is None:
        token, what = args.token, "--token"
    else:
        if not args.token_file.strip():
            raise UserError("--token-file needs the name of the file holding the token")
        path = Path(args.token_file).expanduser()
        what = f"--token-file {path}"
        try:
            token = path.read_text().strip()
        except OSError as e:
            raise UserError(f"{what}: {e.strerror or e}") from None
        except UnicodeDecodeError:
            raise UserError(f"{what} is not a text file: it must hold the token, one line of text") from None
    if token is not None and not token.strip():
        raise UserError("the token is empty")
    if token is not None:
        check_token(token, f"the token ({what})")  # a line break: no client could send it in a header
    return token


def run(args) -> int:
    import asyncio
    import logging

    from vla0.cli.loading import checkpoint_folder, load_checkpoint
    from vla0.model.devices import check_device
    from vla0.serve.hosts import check_bind, check_listen, host_port, listen_host
    from vla0.serve.server import PolicyServer

    args.host = listen_host(args.host)  # --host [::1] as in a URL
    if args.protocol == "vla-eval":
        return run_vla_eval(args)
    if args.camera_map is not None:
        raise UserError("--camera-map is for --protocol vla-eval: vla0's own protocol names the checkpoint's cameras")
    if args.state_form is not None:
        raise UserError("--state-form is for --protocol vla-eval: vla0's own protocol passes obs['state'] untouched")
    token = read_token(args)
    check_bind(args.host, token)  # before minutes of loading weights
    for flag in ("max_batch", "max_connections", "max_pending"):  # before minutes of loading weights
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise UserError(f"--{flag.replace('_', '-')} must be >= 1, got {value}")
    max_message = None
    if args.max_message_mb is not None:
        if not args.max_message_mb > 0 or args.max_message_mb == float("inf"):
            raise UserError(f"--max-message-mb must be a positive number of MiB, got {args.max_message_mb:g}")
        max_message = max(1, int(args.max_message_mb * (1 << 20)))
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port must be 0..65535, got {args.port}")
    policy_dir = checkpoint_folder(args.policy, "--policy")
    check_listen(args.host, args.port)
    check_device(args.device)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s vla0 serve: %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)  # vla0.serve logs connections itself
    policy, identity = load_checkpoint(policy_dir, args, device=args.device)
    extra = {"checkpoint": identity["policy"], "policy_digest": identity.get("policy_digest")}
    server = PolicyServer(
        policy,
        token=token,
        max_batch=args.max_batch,
        extra=extra,
        max_connections=args.max_connections,
        max_pending=args.max_pending,
        max_message_bytes=max_message,
    )
    try:
        asyncio.run(server.serve(args.host, args.port))
    except OSError as e:  # the port was taken meanwhile, the address is not this machine's
        raise UserError(f"cannot listen on {host_port(args.host, args.port)}: {e.strerror or e}") from None
    return 0


def run_vla_eval(args) -> int:
    """``--protocol vla-eval``: the checkpoint as a ``vla0.integrations.vla_eval.VLA0ModelServer``."""
    import logging

    from vla0.cli.loading import checkpoint_folder, load_checkpoint
    from vla0.model.devices import check_device
    from vla0.serve.hosts import check_listen, host_port, is_loopback

    given = [f"--{f.replace('_', '-')}" for f in VLA0_ONLY if getattr(args, f) is not None]
    if given:
        raise UserError(
            f"{', '.join(given)}: only with --protocol vla0 (vla-eval's protocol has no token and no such limits)"
        )
    if not is_loopback(args.host):
        raise UserError(
            f"refusing to listen on {args.host} with --protocol vla-eval: its protocol has no token, "
            "so anyone who can reach it could use the model; bind 127.0.0.1 (vla-eval's Docker "
            "benchmarks share the host's network) or tunnel to it"
        )
    if args.max_batch < 1:
        raise UserError(f"--max-batch must be >= 1, got {args.max_batch}")
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port must be 0..65535, got {args.port}")
    try:
        from vla0.integrations.vla_eval import STATE_FORMS, VLA0ModelServer, parse_camera_map, serve
    except ImportError as e:
        raise UserError(f"--protocol vla-eval needs vla-eval ({e}): pip install 'vla0[vla-eval]'") from None

    camera_map = parse_camera_map(args.camera_map)  # before minutes of loading weights
    state_form = check_choice("--state-form", "robosuite" if args.state_form is None else args.state_form, STATE_FORMS)
    policy_dir = checkpoint_folder(args.policy, "--policy")
    check_listen(args.host, args.port)
    check_device(args.device)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s vla0 serve: %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)
    policy, _ = load_checkpoint(policy_dir, args, device=args.device)
    server = VLA0ModelServer(policy, camera_map=camera_map, state_form=state_form, max_batch_size=args.max_batch)
    try:
        serve(server, args.host, args.port, name=str(policy_dir))
    except OSError as e:
        raise UserError(f"cannot listen on {host_port(args.host, args.port)}: {e.strerror or e}") from None
    return 0
