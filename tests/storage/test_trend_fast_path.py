"""The trend answer is exactly that of a straightforward implementation, on both engines.

``repo.drift_trend`` reads its points with its own query, writes the charts'
results into them from lists and runs the EWMA as a linear filter. The reference below is
the plain way: ``repository.trends`` for the points, and the three charts as loops over the
textbook recursions. Over a seeded random history of 2,000 sessions with a drift, a few
missing values, two profiles and a few conditions, every value, flag and limit must be
equal, not close.
"""

from __future__ import annotations

import datetime as dt
import itertools
import json
import math
from typing import Any

import numpy as np
import pytest
from sqlalchemy import insert

from app.core.drift import DriftSettings
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import AnalysisResult, QASession
from tests.db_factories import add_device

T0 = dt.datetime(2020, 1, 6, 7, 30, tzinfo=dt.UTC)
N = 2000
METRIC = "max_rmse.si_mm"


def _reference(
    s: Any,
    device_id: int,
    *,
    since: dt.datetime | None = None,
    baseline_n: int = 20,
    baseline_sessions: list[int] | None = None,
    st: DriftSettings | None = None,
) -> dict[str, Any]:
    st = st or DriftSettings()
    every = repo.trends(s, device_id, METRIC).to_dict()  # the whole history, all fields
    shown = repo.trends(s, device_id, METRIC, since=since).to_dict()
    pts = every["points"]
    ids = [p["session_id"] for p in pts]
    valued = [i for i, p in enumerate(pts) if p["value"] is not None]
    if baseline_sessions:
        base = [i for i in valued if ids[i] in set(baseline_sessions)]
        complete = len(base) >= 2
    else:
        base = valued[:baseline_n]
        complete = len(base) >= baseline_n
    for p in pts:
        p["status"] = repo.metric_status(p["value"], p["tolerance"], p["action"])
        p.update(drift=None, drift_rules=[], in_baseline=False, ewma=None)
        p.update(cusum_pos=None, cusum_neg=None)
    for i in base:
        pts[i]["in_baseline"] = True
    limits = None
    mean = sigma = None
    if complete:
        xb = [pts[i]["value"] for i in base]
        mean = float(np.mean(xb))  # the baseline's definition (numpy's summation)
        sigma = float(np.mean([abs(b - a) for a, b in itertools.pairwise(xb)])) / 1.128
        lam, width = st.ewma_lambda, st.ewma_width
        asym = width * sigma * math.sqrt(lam / (2.0 - lam))
        limits = {
            "center": mean, "sigma": sigma,
            "ucl": mean + st.shewhart_width * sigma, "lcl": mean - st.shewhart_width * sigma,
            "ewma_ucl": mean + asym, "ewma_lcl": mean - asym,
            "cusum_h": st.cusum_h * sigma, "cusum_k": st.cusum_k * sigma,
        }  # fmt: skip
        for i in base:
            pts[i]["drift"] = False
        watched = [i for i in valued if i > base[-1]]
        n = np.arange(1, len(watched) + 1)
        halves = width * sigma * np.sqrt(lam / (2.0 - lam) * (1.0 - (1.0 - lam) ** (2 * n)))
        z, cp, cn = mean, 0.0, 0.0
        for i, half in zip(watched, halves.tolist(), strict=True):
            x = pts[i]["value"]
            z = lam * x + (1.0 - lam) * z
            cp = max(0.0, x - (mean + st.cusum_k * sigma) + cp)
            cn = max(0.0, (mean - st.cusum_k * sigma) - x + cn)
            rules = []
            if abs(x - mean) > st.shewhart_width * sigma:
                rules.append("shewhart")
            if z > mean + half or z < mean - half:
                rules.append("ewma")
            if cp > st.cusum_h * sigma or cn > st.cusum_h * sigma:
                rules.append("cusum")
            pts[i].update(drift=bool(rules), drift_rules=rules, ewma=z, cusum_pos=cp, cusum_neg=cn)
    by_id = {p["session_id"]: p for p in pts}
    out_points = [by_id[p["session_id"]] for p in shown["points"]]
    flagged = [p for p in out_points if p["drift"]]
    shown.update(
        points=out_points,
        baseline={
            "kind": "sessions" if baseline_sessions else "first_n",
            "n_requested": len(baseline_sessions) if baseline_sessions else baseline_n,
            "n": len(base),
            "session_ids": [ids[i] for i in base],
            "from": pts[base[0]]["at"] if base else None,
            "to": pts[base[-1]]["at"] if base else None,
            "mean": mean,
            "sigma": sigma,
            "complete": complete,
        },
        control_limits=limits,
        drift_settings={
            "ewma_lambda": st.ewma_lambda,
            "ewma_width": st.ewma_width,
            "cusum_k": st.cusum_k,
            "cusum_h": st.cusum_h,
            "shewhart_width": st.shewhart_width,
        },
        first_drift_session_id=flagged[0]["session_id"] if flagged else None,
        n_drift=len(flagged),
    )
    return shown


def _random_history(db: Database) -> tuple[int, list[int], set[int]]:
    """2,000 daily sessions: noise, a slow drift and a step, some values missing."""
    rng = np.random.default_rng(20260105)
    x = 0.3 + 0.02 * rng.standard_normal(N)
    x[800:] += np.linspace(0.0, 0.05, N - 800)  # a slow drift
    x[1500:] -= 0.08  # and a step down
    x[rng.choice(N, 5, replace=False)] += 0.2  # outliers
    missing = set(rng.choice(N, 30, replace=False).tolist())
    with db.transaction() as s:
        dev = add_device(s).id
        profiles = [("srs", 1, 0.5, 1.0), ("srs", 2, 0.35, 0.6)]
        snaps = {
            (n, v): {"translation_tolerance_mm": tol, "translation_action_mm": act}
            for n, v, tol, act in profiles
        }
        first = s.execute(insert(QASession).returning(QASession.id), [_session(dev, 0, "on")])
        first_id = first.scalar_one()
        sessions = [
            _session(dev, d, ("on", "off", "dim")[int(rng.integers(3))]) for d in range(1, N)
        ]
        s.execute(insert(QASession), sessions)
        ids = list(range(first_id, first_id + N))
        results = []
        for d, sid in enumerate(ids):
            name, version = ("srs", 1) if d < 1200 else ("srs", 2)
            summary = {"max_rmse.lr_mm": 0.1}
            if d not in missing:
                summary[METRIC] = float(x[d])
            results.append(
                {"session_id": sid, "created_at": T0 + dt.timedelta(days=d, minutes=4),
                 "software_version": "0.1.0", "method": "joint", "reference": "intended",
                 "document": {"verdict": {"status": "ok"}}, "summary": summary,
                 "verdict_status": "ok" if x[d] < 0.5 else "tolerance",
                 "profile_name": name, "profile_version": version,
                 "profile_snapshot": snaps[(name, version)], "is_current": True}
            )  # fmt: skip
        rids = s.scalars(
            insert(AnalysisResult).returning(AnalysisResult.id, sort_by_parameter_order=True),
            results,
        ).all()
        # Written in bulk here, so their metric rows too (save_result writes them itself).
        repo.save_result_metrics(
            s, {rid: r["summary"] for rid, r in zip(rids, results, strict=True)}
        )
    return dev, ids, {ids[d] for d in missing}


def _session(dev: int, d: int, lights: str) -> dict[str, Any]:
    at = T0 + dt.timedelta(days=d)
    return {
        "device_id": dev, "protocol_name": "daily-quick", "protocol_version": 1,
        "profile_name": "srs", "profile_version": 1, "created_at": at, "started_at": at,
        "finished_at": at + dt.timedelta(minutes=4), "conditions": {"room_lights": lights},
        "analysis_options": {}, "status": "completed", "source": "import",
        "idempotency_key": f"fast-path-{d}",
    }  # fmt: skip


def _same(a: dict[str, Any], b: dict[str, Any]) -> None:
    # Equal as Python values and as the JSON the API writes (so no 0.0 / -0.0 or int /
    # float differences hide behind ==).
    assert a == b
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


@pytest.mark.parametrize(
    "case",
    ["whole", "since", "baseline_n", "baseline_sessions", "settings"],
)
def test_fast_trend_equals_the_reference(db: Database, case: str) -> None:
    dev, ids, no_value = _random_history(db)
    since = T0 + dt.timedelta(days=1234, hours=1)
    with db.session() as s:
        if case == "whole":
            got, want = repo.drift_trend(s, dev, METRIC), _reference(s, dev)
        elif case == "since":
            got = repo.drift_trend(s, dev, METRIC, since=since)
            want = _reference(s, dev, since=since)
        elif case == "baseline_n":
            got = repo.drift_trend(s, dev, METRIC, since=since, baseline_n=200)
            want = _reference(s, dev, since=since, baseline_n=200)
        elif case == "baseline_sessions":
            # Partly before `since` (hidden) and partly after (shown).
            chosen = [i for i in ids[300:340] + ids[1300:1310] if i not in no_value]
            got = repo.drift_trend(s, dev, METRIC, since=since, baseline_sessions=chosen)
            want = _reference(s, dev, since=since, baseline_sessions=chosen)
        else:
            st = DriftSettings(ewma_lambda=0.05, ewma_width=2.7, cusum_k=0.25, cusum_h=5.0)
            got = repo.drift_trend(s, dev, METRIC, settings=st)
            want = _reference(s, dev, st=st)
    # The series must exercise what is compared: flags of every rule, gaps, two profiles.
    pts = got["points"]
    assert len(pts) == (N if case in ("whole", "settings") else N - 1235)
    rules = {r for p in pts for r in p["drift_rules"]}
    assert rules == {"shewhart", "ewma", "cusum"}
    assert any(p["value"] is None for p in pts)
    assert len({p["tolerance"] for p in pts}) == 2 - (case not in ("whole", "settings"))
    assert 0 < got["n_drift"] < len(pts)
    _same(got, want)
