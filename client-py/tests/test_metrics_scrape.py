"""The Prometheus endpoint of a real sentineld (docs/metrics.md), read by an independent parser:
prometheus_client's `text_string_to_metric_families`. The test drives known checks, a refusal,
episodes and an alarm through the Python client, scrapes /metrics over HTTP and checks that the
parsed counters equal what it did, and that every metric the Grafana dashboard
(config/grafana-sentinel.json) queries is one the daemon exports."""

from __future__ import annotations

import json
import re
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

import sentinel
from client_helpers import ROOT, Daemon, calibration_file, drifting_batches

B, H, K, A = 16, 8, 4, 2





class MetricsDaemon(Daemon):
    """A test daemon (client_helpers.Daemon) with the endpoint on a free loopback port."""

    def start(self) -> None:
        text = self.config.read_text()
        if "[metrics]" not in text:
            self.config.write_text(text + '[metrics]\nlisten = "127.0.0.1:0"\n')
        super().start()

    @property
    def metrics_url(self) -> str:
        deadline = time.monotonic() + 30
        while True:
            found = re.search(r"metrics endpoint listening on (http://\S+/metrics)", self.log.read_text())
            if found:
                return found.group(1)
            assert time.monotonic() < deadline, self.log.read_text()
            time.sleep(0.05)


def scrape(url: str) -> dict:
    """{(sample name, frozenset of labels): value} of one scrape, parsed by prometheus_client."""
    with urllib.request.urlopen(url, timeout=10) as r:
        assert r.status == 200
        assert r.headers["Content-Type"].startswith("text/plain; version=0.0.4")
        text = r.read().decode()
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def value(samples: dict, name: str, **labels) -> float:
    key = (name, frozenset(labels.items()))
    assert key in samples, f"no sample {name}{labels}; have {sorted(k for k in samples if k[0] == name)}"
    return samples[key]


@pytest.fixture
def metrics_daemon(tmp_path):
    d = MetricsDaemon(tmp_path, "metrics", {"pycal": calibration_file("pycal", 1e-6)})
    yield d
    d.stop()


def test_scraped_counters_equal_what_the_client_did(metrics_daemon):
    url = metrics_daemon.metrics_url
    batches = drifting_batches(7, 6, B, H, A)
    with metrics_daemon.connect() as mon:
        # A calibrated task: 5 checks, the alarm is raised (stac_mmd above 1e-6 at query 1).
        with mon.episode("pycal", h=H, k=K, batch=B, action_dim=A) as ep:
            assert not ep.uncalibrated
            alarms = [ep.check(batches[i]).alarm for i in range(5)]
            ep.end(success=False)
        assert any(alarms)
        # An uncalibrated task: 4 checks, one zero-copy batch with a NaN refused by the daemon.
        with mon.episode("pyplain", h=H, k=K, batch=B, action_dim=A) as ep:
            for i in range(3):
                ep.check(batches[i])
            buf = ep.loan()
            np.copyto(buf, batches[3])
            buf[2, 1, 0] = np.nan
            with pytest.raises(sentinel.InvalidInput):
                ep.check(buf)
            ep.check(batches[3])
            ep.end(success=True)
        s = scrape(url)
        assert value(s, "sentinel_clients") == 1
    assert value(s, "sentinel_checks_total", task="pycal", outcome="ok") == 5
    assert value(s, "sentinel_checks_total", task="pyplain", outcome="ok") == 4
    assert value(s, "sentinel_checks_total", task="pyplain", outcome="non_finite") == 1
    assert value(s, "sentinel_checks_total", task="", outcome="unknown_episode") == 0
    assert sum(v for (n, _), v in s.items() if n == "sentinel_checks_total") == 10
    assert value(s, "sentinel_episodes_begun_total", task="pycal") == 1
    assert value(s, "sentinel_episodes_begun_total", task="pyplain") == 1
    assert value(s, "sentinel_episodes_ended_total", task="pycal", success="false") == 1
    assert value(s, "sentinel_episodes_ended_total", task="pyplain", success="true") == 1
    assert value(s, "sentinel_episodes_aborted_total", task="pyplain", reason="client_died") == 0
    assert value(s, "sentinel_alarms_total", task="pycal", detector="stac_mmd") == 1
    assert value(s, "sentinel_alarmed_episodes_total", task="pycal") == 1
    assert value(s, "sentinel_alarmed_episodes_total", task="pyplain") == 0
    assert value(s, "sentinel_open_episodes") == 0
    assert value(s, "sentinel_calibrated_tasks") == 1
    # The histogram: cumulative buckets, +Inf equal to the count, one observation per scored check.
    assert value(s, "sentinel_check_compute_seconds_count", task="pyplain") == 4
    buckets = sorted(
        (float(dict(labels)["le"]), v)
        for (n, labels), v in s.items()
        if n == "sentinel_check_compute_seconds_bucket" and dict(labels)["task"] == "pycal"
    )
    assert buckets[-1] == (float("inf"), 5)
    assert all(a[1] <= b[1] for a, b in zip(buckets, buckets[1:])), buckets
    assert 0 < value(s, "sentinel_check_compute_seconds_sum", task="pycal") < 5

    # The recording (the helper's daemon records every task): bytes and the two folders.
    metrics_daemon.recorded("pyplain")
    deadline = time.monotonic() + 20
    while value(s := scrape(url), "sentinel_recordings_written_total") < 2:
        assert time.monotonic() < deadline, s
        time.sleep(0.05)
    assert value(s, "sentinel_recording_bytes_written_total") > 0
    assert value(s, "sentinel_recording_failures_total") == 0

    # Only /metrics is served.
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(url.replace("/metrics", "/"), timeout=10)
    assert e.value.code == 404


def test_every_dashboard_query_names_an_exported_metric(metrics_daemon):
    """config/grafana-sentinel.json: valid JSON, every panel's every expression names metrics
    the daemon exports (with recording on, before any VLM series; those come from docs/metrics.md's
    list, which the Rust test of the endpoint does not cover)."""
    with metrics_daemon.connect() as mon, mon.episode("pycal", h=H, k=K, batch=B, action_dim=A) as ep:
        ep.check(drifting_batches(1, 1, B, H, A)[0])
    families = {f.name: f.type for f in text_string_to_metric_families(urllib.request.urlopen(
        metrics_daemon.metrics_url, timeout=10).read().decode())}
    exported = set()
    for name, kind in families.items():
        exported |= {name + "_total"} if kind == "counter" else {name}
        if kind == "histogram":
            exported |= {name + "_bucket", name + "_sum", name + "_count"}
    # The VLM series exist once a VLM monitor runs (docs/metrics.md lists them).
    vlm = {"sentinel_vlm_requests_total", "sentinel_vlm_queries_total", "sentinel_vlm_request_seconds_bucket",
           "sentinel_vlm_request_seconds_sum", "sentinel_vlm_request_seconds_count"}
    docs = (ROOT / "docs" / "metrics.md").read_text()
    for name in ["sentinel_vlm_requests_total", "sentinel_vlm_queries_total", "sentinel_vlm_request_seconds"]:
        assert name in docs, name
    dashboard = json.loads((ROOT / "config" / "grafana-sentinel.json").read_text())
    panels = dashboard["panels"]
    assert len(panels) >= 6
    names = set()
    for panel in panels:
        if panel.get("type") == "row":
            continue
        assert panel.get("targets"), panel["title"]
        for target in panel["targets"]:
            used = set(re.findall(r"\b(sentinel_[a-z_]+)\b", target["expr"]))
            assert used, (panel["title"], target["expr"])
            assert used <= exported | vlm, (panel["title"], used - exported - vlm)
            names |= used
    # The dashboard covers what the brief of the fleet asks for.
    for needed in ["sentinel_checks_total", "sentinel_alarms_total", "sentinel_check_compute_seconds_bucket",
                   "sentinel_open_episodes", "sentinel_vlm_request_seconds_bucket", "sentinel_vlm_requests_total",
                   "sentinel_recording_bytes_written_total", "sentinel_recording_failures_total"]:
        assert needed in names, needed
    variables = {v["name"] for v in dashboard["templating"]["list"]}
    assert {"instance", "task"} <= variables
