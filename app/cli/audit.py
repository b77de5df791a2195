"""``trackqa audit verify``: check the audit log's hash chain and every result's content hash.

Exit status 0 when the chain is intact and every result document matches its hash (the
number of events and the head hash are printed: note the head hash elsewhere to anchor
the chain), 1 with the first event that was edited, deleted or inserted out of order, or
the first result whose document no longer matches its hash. The database is only read.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from app.cli import CliError, db_option


def register(subparsers: Any) -> None:
    audit = subparsers.add_parser("audit", help="check the records")
    sub = audit.add_subparsers(dest="audit_command", metavar="ACTION", required=True)
    verify = sub.add_parser(
        "verify",
        help="verify the audit chain and the result hashes; non-zero exit on tampering",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    db_option(verify)
    verify.set_defaults(func=_verify)


def _verify(args: argparse.Namespace) -> int:
    from sqlalchemy import select
    from sqlalchemy.exc import SQLAlchemyError

    from app.records import document_fault
    from app.settings import database_url
    from app.storage.audit import verify_audit_log
    from app.storage.engine import Database, DatabaseError, resolve_url
    from app.storage.models import AnalysisResult

    url = resolve_url(database_url(args.db))
    try:
        db = Database(url)
    except DatabaseError as exc:
        raise CliError(str(exc)) from None
    try:
        with db.session() as s:
            report = verify_audit_log(s)
            bad_result: tuple[int, str] | None = None
            n_results = 0
            rows = s.execute(
                select(AnalysisResult.id, AnalysisResult.document, AnalysisResult.content_sha256)
                .order_by(AnalysisResult.id)
                .execution_options(yield_per=200)
            )
            for rid, document, stored in rows:
                n_results += 1
                fault = document_fault(document or {}, stored)
                if fault is not None:
                    bad_result = (rid, fault)
                    break
    except SQLAlchemyError as exc:
        orig = getattr(exc, "orig", None) or exc
        first = (str(orig).strip().splitlines() or [type(orig).__name__])[0]
        raise CliError(f"cannot read the records (is the database migrated?): {first}") from None
    finally:
        db.dispose()
    if not report.ok:
        print(f"audit log BROKEN at event {report.event_id} ({report.problem}): {report.message}")
        print(f"{report.n_events} event(s) read; the chain is intact before that point")
        return 1
    print(f"audit log intact: {report.n_events} event(s), head hash {report.head_hash or '-'}")
    if bad_result is not None:
        print(
            f"result {bad_result[0]} {bad_result[1]}: its document does not match", file=sys.stdout
        )
        return 1
    print(f"results intact: {n_results} document(s) match their content hash")
    return 0
