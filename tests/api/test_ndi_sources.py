"""The device form's ``ndi:`` tracker sources: the URL's rules, the tracker host allow-list
(``TRACKQA_TRACKER_HOSTS``) and the ROM directory, refused in words before anything opens."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.settings import Settings
from tests.api.conftest import Api, api_for


@pytest.fixture
def api_ndi(db_url: str, tmp_path: Path) -> Iterator[Api]:
    (tmp_path / "probe.rom").write_bytes(b"NDI\x00" + bytes(60))
    settings = Settings(
        database_url=db_url,
        sim_speed=math.inf,
        tracker_hosts=["vega.example.org", "10.1.2.3:8765"],
        ndi_rom_dir=str(tmp_path),
    )
    yield from api_for(settings)


def _post(api: Api, source: str) -> tuple[int, dict]:
    r = api.post(
        "/api/v1/devices",
        "physicist",
        json={"name": "vega", "kind": "ir", "tracker_source": source},
    )
    return r.status_code, r.json()


@pytest.mark.parametrize(
    "source",
    [
        "ndi://vega.example.org?rom=probe.rom",
        "ndi://10.1.2.3:8765?rom=probe.rom&timeout_s=3",
        "ndi:/dev/ttyUSB0?rom=probe.rom&reply=tx",
        "ndi:/dev/serial/by-id/usb-NDI_Polaris-if00?rom=probe.rom",
    ],
)
def test_listed_hosts_and_local_ports_with_a_rom_there_are_accepted(
    api_ndi: Api, source: str
) -> None:
    code, body = _post(api_ndi, source)
    assert code == 201, body
    assert body["tracker_source"] == source


@pytest.mark.parametrize(
    ("source", "words"),
    [
        ("ndi://evil.example.org?rom=probe.rom", "tracker host 'evil.example.org' is not in"),
        ("ndi://10.1.2.3:8766?rom=probe.rom", "is not in TRACKQA_TRACKER_HOSTS"),
        ("ndi://127.0.0.1:8765?rom=probe.rom", "is not in TRACKQA_TRACKER_HOSTS"),
        ("ndi://vega.example.org?rom=other.rom", "ROM file other.rom is not in"),
        ("ndi://vega.example.org?rom=../../etc/passwd", "may not contain '..'"),
        ("ndi://vega.example.org?rom=/etc/shadow", "without a directory"),
        ("ndi://vega.example.org", "give the tool's ROM file"),
        ("ndi://vega.example.org?rom=probe.rom&log=x", "option 'log' is unknown"),
        ("ndi:/etc/passwd?rom=probe.rom", "is not a serial device"),
        ("ndi://vega.example.org?rom=probe.rom&timeout_s=1e9", "0.2..60"),
        ("ndi://vega.example.org:0?rom=probe.rom", "port must be"),
        ("ndi://vega.example.org?rom=pr\u00f6be.rom", "only printable ASCII"),
    ],
)
def test_bad_ndi_sources_are_refused_in_words(api_ndi: Api, source: str, words: str) -> None:
    code, body = _post(api_ndi, source)
    assert code == 422 and body["code"] == "invalid_tracker_source", body
    assert body["detail"].startswith("Tracker source: ") and words in body["detail"], body


def test_without_a_host_list_no_network_tracker_is_accepted(api: Api) -> None:
    code, body = _post(api, "ndi://vega.example.org?rom=probe.rom")
    assert code == 422 and "none are listed" in body["detail"]
