"""``trackqa protocol predict``: what a protocol will measure, before it runs."""

from __future__ import annotations

import json
from typing import Any

from app.cli import CliError, load_protocol, read_json_file
from app.core.protocols import BUILTIN_PROTOCOLS
from app.core.simulator import TRACKER_PRESETS
from app.core.tolerances import BUILTIN_PROFILES, ToleranceError, ToleranceProfile


def register(sub: Any) -> None:
    p = sub.add_parser("protocol", help="protocol tools: predict a protocol's uncertainty")
    psub = p.add_subparsers(dest="protocol_command", metavar="SUBCOMMAND", required=True)
    pr = psub.add_parser(
        "predict",
        help="predicted calibration and evaluation uncertainty (Cramér–Rao bound) and time",
    )
    pr.add_argument(
        "protocol", metavar="NAME|FILE", help=f"{', '.join(BUILTIN_PROTOCOLS)} or a JSON file"
    )
    pr.add_argument("--tracker", default="polaris-like", choices=sorted(TRACKER_PRESETS))
    pr.add_argument(
        "--profile",
        default="srs",
        help="tolerance profile of the adaptive-dwell targets: "
        f"{', '.join(BUILTIN_PROFILES)} or a JSON file",
    )
    pr.add_argument(
        "--no-phantom-error", action="store_true", help="a perfect phantom (no pose scatter)"
    )
    pr.add_argument("--json", action="store_true", help="print the prediction as JSON")
    pr.set_defaults(func=_cmd_predict)


def _cmd_predict(args: Any) -> int:
    from app.core.design import format_prediction, predict_protocol

    protocol = load_protocol(args.protocol)
    profile: Any = args.profile
    if profile.endswith(".json"):
        try:
            profile = ToleranceProfile.from_dict(read_json_file(profile))
        except (ToleranceError, TypeError) as exc:
            raise CliError(f"{args.profile}: {exc}") from None
    elif profile not in BUILTIN_PROFILES:
        raise CliError(f"unknown profile {profile!r}; built in: {', '.join(BUILTIN_PROFILES)}")
    pred = predict_protocol(
        protocol, args.tracker, profile, phantom_error=not args.no_phantom_error
    )
    if args.json:
        print(json.dumps(pred.to_dict(), indent=2))
    else:
        print(format_prediction(pred))
    return 0
