"""Random JSON thrown at the write endpoints never gets a 500 or a non-JSON answer."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.api.conftest import Api

_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=30)
)
_json = st.recursive(
    _scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4)
    ),
    max_leaves=12,
)
_keys = st.sampled_from(
    ["name", "kind", "room", "axis_mapping", "qa_frequency_days", "device_id", "phantom_id",
     "protocol", "profile", "conditions", "method", "poses", "port_url", "geometry"]
)  # fmt: skip
_bodies = st.dictionaries(_keys, _json, max_size=6) | _json

PATHS = ("/api/v1/devices", "/api/v1/phantoms", "/api/v1/sessions", "/api/v1/protocols")


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(body=_bodies, path=st.sampled_from(PATHS))
def test_random_bodies_get_clear_json_answers(api: Api, body: object, path: str) -> None:
    r = api.client.post(path, json=body, headers=api.h("admin"))
    assert r.status_code in (201, 409, 422, 503), (path, body, r.status_code, r.text)
    doc = r.json()
    if r.status_code != 201:
        assert isinstance(doc["detail"], str) and doc["detail"] and "\n" not in doc["detail"]
        assert isinstance(doc["code"], str)
