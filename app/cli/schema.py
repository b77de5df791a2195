"""``trackqa schema``: the published contracts, generated from the code.

``trackqa schema result`` prints the JSON Schema of the result document (the same text as
docs/result-schema.json); ``trackqa schema trends`` that of the trends answer, drift flags
included (docs/trends-schema.json); ``trackqa schema vocab-js`` prints the frontend's
vocabulary module (frontend/js/vocab.js), made from the API's OpenAPI schema.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "schema",
        help="print a published contract (the result document's JSON Schema, ...)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("which", choices=("result", "trends", "vocab-js"), help="what to print")
    p.set_defaults(func=_cmd_schema)


def result_schema_text() -> str:
    """The result document's JSON Schema as the text docs/result-schema.json holds."""
    from app.contracts.result import result_json_schema

    return json.dumps(result_json_schema(), indent=2, ensure_ascii=False) + "\n"


def trends_schema_text() -> str:
    """The trends answer's JSON Schema as the text docs/trends-schema.json holds."""
    from app.api.routes.trends import TrendOut

    schema = TrendOut.model_json_schema(mode="serialization")
    return json.dumps(schema, indent=2, ensure_ascii=False) + "\n"


def _cmd_schema(args: argparse.Namespace) -> int:
    if args.which == "result":
        print(result_schema_text(), end="")
    elif args.which == "trends":
        print(trends_schema_text(), end="")
    else:
        from app.api.vocab_js import vocab_js

        print(vocab_js(), end="")
    return 0
