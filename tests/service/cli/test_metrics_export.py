"""Metrics export: a small job on a live head with metrics export on; the node's Prometheus endpoint,
scraped over HTTP, carries every metric the runtime declares under the name docs/operations.md gives,
and every panel of deploy/grafana/egomono4d.json queries an exported (or declared training) metric."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[3]
_NAME = re.compile(r"\bray_egomono4d_[a-z0-9_]+")
_NAME_MATCHER = re.compile(r'__name__=~"([^"]+)"')  # a panel's metric-name regex (PromQL matchers are anchored)
_UNIT = re.compile(r"_1(?=(?:_total|_bucket|_sum|_count)?$)")


def unitless(names: set[str]) -> set[str]:
    """The names without Ray's unit suffix `_1`: whether the exporter writes it depends on the installed
    OpenTelemetry / prometheus_client versions (0.67b1 drops it), so names are compared without it and
    the dashboard matches both forms (`ray_egomono4d_clips(_1)?_total`)."""
    return {_UNIT.sub("", n) for n in names}


def panel_queries(expr: str) -> list[str]:
    """The metric-name regexes a panel expression selects by (`{__name__=~"..."}`), plus any plain names."""
    return _NAME_MATCHER.findall(expr) + [n for n in _NAME.findall(_NAME_MATCHER.sub("", expr))]


def prometheus_names(name: str, kind: str) -> set[str]:
    """What Prometheus sees for a `ray.util.metrics` metric (Ray 2.60: OpenTelemetry, unit "1"):
    `ray_` + name + `_1`; counters end in `_total` (a trailing `_total` of the name moves after the
    `_1`); histograms are `_1_bucket`, `_1_sum`, `_1_count`."""
    if kind == "counter":
        base = name[: -len("_total")] if name.endswith("_total") else name
        return {f"ray_{base}_1_total"}
    if kind == "histogram":
        return {f"ray_{name}_1_{part}" for part in ("bucket", "sum", "count")}
    return {f"ray_{name}_1"}


def _declared(module) -> list[tuple[str, str]]:
    out = []
    for m in module.DECLARED_METRICS:
        name, kind = (m.name, m.kind) if hasattr(m, "name") else (m[0], m[1])
        out.append((name, kind))
    return out


def _scrape(url: str) -> tuple[set[str], str]:
    body = urllib.request.urlopen(url, timeout=10).read().decode()
    names = {re.split(r"[{ ]", line, maxsplit=1)[0] for line in body.splitlines() if line and not line.startswith("#")}
    return names, body


def _status_counts(body: str) -> dict[str, float]:
    """clips{ok} and shards{committed|quarantined} counter totals in a scrape body."""
    return {key: sum(float(v) for v in re.findall(
            rf'^ray_egomono4d_{metric}(?:_1)?_total\{{[^}}]*status="{status}"[^}}]*\}} (\S+)$', body, re.M))
            for key, (metric, status) in {"clips_ok": ("clips", "ok"), "committed": ("shards", "committed"),
                                          "quarantined": ("shards", "quarantined")}.items()}  # fmt: skip


def test_prometheus_names_rule():
    assert prometheus_names("egomono4d_clips_total", "counter") == {"ray_egomono4d_clips_1_total"}
    assert prometheus_names("egomono4d_pseudolabel_clips", "counter") == {"ray_egomono4d_pseudolabel_clips_1_total"}
    assert prometheus_names("egomono4d_queue_depth", "gauge") == {"ray_egomono4d_queue_depth_1"}
    assert "ray_egomono4d_stage_latency_s_1_bucket" in prometheus_names("egomono4d_stage_latency_s", "histogram")


def test_declared_metrics_exported_and_dashboard_panels_name_them(live_head, synthetic_shards, tmp_path):
    import service.runtime.metrics as runtime_metrics
    import service.train.metrics as training_metrics

    runtime = _declared(runtime_metrics)
    assert {n for n, _ in runtime} >= {"egomono4d_frames_total", "egomono4d_clips_total", "egomono4d_shards_total",
                                        "egomono4d_frames_per_second", "egomono4d_queue_depth",
                                        "egomono4d_stage_latency_s", "egomono4d_replica_busy_fraction"}  # fmt: skip
    expected = set().union(*(prometheus_names(n, k) for n, k in runtime))

    folder, _ = synthetic_shards(2, 2)
    shards = tmp_path / "shards"
    shards.mkdir()
    for tar in sorted(folder.glob("*.tar")):
        shutil.copy(tar, shards / tar.name)
    (shards / "zz-not-a-tar.tar").write_bytes(b"not a tar" * 64)  # quarantined: the shards{quarantined} series
    spec = {
        "inputs": {"shards": [f"{shards}/*.tar"]}, "output": {"url": str(tmp_path / "out")},
        "model": {"name": "stand_in", "stand_in_latency_s": 0.5, "batch_windows": 2},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "flow": {"dis_preset": "ultrafast"}, "tracks": {"grid_size": 4},
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 2},
        "retries": {"max_attempts": 3},
    }  # fmt: skip
    (tmp_path / "job.yaml").write_text(yaml.safe_dump(spec))
    # the head is shared with other CLI tests: their jobs' counters may still be in the scrape
    before = _status_counts(_scrape(live_head.metrics_url)[1])
    driver = subprocess.Popen(
        [sys.executable, "-m", "tests.service.cli.metrics_driver", str(tmp_path / "job.yaml"), live_head.gcs_address],
        cwd=REPO, env=live_head.env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    # Scrape all along: a gauge is exported while its process keeps reporting it (Ray drops a gauge
    # ~2 report intervals after its last report, e.g. a replica's once the job has ended).
    names: set[str] = set()
    bodies: list[str] = []  # every scrape, in order: Prometheus' samples of the job
    stop = threading.Event()

    def scrape_all_along():
        while not stop.is_set():
            try:
                found, body = _scrape(live_head.metrics_url)
                names.update(found)
                bodies.append(body)
            except OSError:
                pass
            stop.wait(0.5)

    scraper = threading.Thread(target=scrape_all_along, daemon=True)
    scraper.start()
    try:
        line = driver.stdout.readline()
        assert line, f"driver ended without a summary: {driver.stderr.read()[-3000:]}"
        summary = json.loads(line)
        assert summary["committed"] == 2 and summary["quarantined"] == 1 and summary["retries"] >= 1, summary
        time.sleep(3)  # a report interval or two: the driver's last increments reach the agent
        # (`(?:_1)?`: the unit suffix depends on the OpenTelemetry exporter's version; the names are checked below)
        # issue 20 item 10: every counter is exported at 0 when the job starts, for each label value it uses, so
        # the Retries panel's own expression, increase() over the job's scrapes, counts the job's shard retry
        from service.runtime.metrics import COUNTER_LABELS

        for metric, label_sets in COUNTER_LABELS.items():  # the attribute is the metric's name part
            for tags in label_sets:
                label = "".join(f'[^}}]*{k}="{v}"' for k, v in tags.items())
                pattern = rf"^ray_egomono4d_{metric}(?:_1)?_total\{{{label}[^}}]*\}} (\S+)$" if tags else \
                    rf"^ray_egomono4d_{metric}(?:_1)?_total(?:\{{[^}}]*\}})? (\S+)$"
                assert any(re.search(pattern, b, re.M) for b in bodies), f"{metric}{tags} never exported"
        retries = [sum(float(v) for v in re.findall(r'^ray_egomono4d_retries(?:_1)?_total\{[^}]*unit="shard"[^}]*\} (\S+)$',
                                                      b, re.M)) for b in bodies if 'unit="shard"' in b]
        assert retries and retries[-1] - retries[0] >= 1, f"increase(retries{{unit=shard}}) over the job: {retries}"

        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not unitless(expected) <= unitless(names):
            time.sleep(1)
        stop.set()
        scraper.join(timeout=15)
        assert unitless(expected) <= unitless(names), f"not exported: {sorted(unitless(expected) - unitless(names))}; egomono4d ones seen: " + str(
            sorted(n for n in names if "egomono4d" in n))
        from service.pseudolabel.kind import PseudoLabelKind

        # declared but not exported by this reconstruct job: the training metrics and the pseudo-label kind's
        other_kinds = _declared(training_metrics) + [(m.name, m.kind) for m in PseudoLabelKind.metric_names.values()]
        training = set().union(*(prometheus_names(n, k) for n, k in other_kinds))
        undeclared = unitless({n for n in names if n.startswith("ray_egomono4d_")}) - unitless(expected | training)
        assert not undeclared, f"exported but declared nowhere: {sorted(undeclared)}"
        # values, read from the scrape (independent of the job's own summary): 4 clips ok, 2 + 1 shards;
        # the driver's last increments reach the agent within a report interval or two
        want = {"clips_ok": 4, "committed": 2, "quarantined": 1}
        deadline, counts = time.monotonic() + 30, {}
        while time.monotonic() < deadline:
            now = _status_counts(_scrape(live_head.metrics_url)[1])
            counts = {k: now[k] - before[k] for k in now}
            if counts == want or now == want:  # earlier jobs' series kept, or already dropped by Ray
                counts = want
                break
            time.sleep(1)
        assert counts == want, f"scraped {now}, before the job {before}"
    finally:
        stop.set()
        driver.stdin.close()
        try:
            driver.wait(timeout=60)
        except subprocess.TimeoutExpired:
            driver.kill()
            driver.wait(timeout=10)

    # docs give every exported runtime name exactly
    docs = (REPO / "docs" / "operations.md").read_text()
    for name in sorted(expected):
        shown = name if not name.endswith(("_sum", "_count")) else name.rsplit("_", 1)[0] + "_bucket"
        assert f"`{shown}`" in docs, f"docs/operations.md does not name {shown}"
    # every dashboard panel queries something exported here or a declared training metric
    dashboard = json.loads((REPO / "deploy" / "grafana" / "egomono4d.json").read_text())
    panels = [p for p in dashboard["panels"] if p["type"] != "row"]
    assert len(panels) >= 10
    known = names | training
    for panel in panels:
        queried = {q for t in panel["targets"] for q in panel_queries(t["expr"])}
        assert queried, panel["title"]
        unknown = {q for q in queried if not any(re.fullmatch(q, n) for n in known)}
        assert not unknown, f"panel {panel['title']!r} queries {sorted(unknown)}: neither exported nor declared"
        # each query matches a name in both exporter forms: with and without the unit suffix `_1`
        for q in queried:
            for n in (n for n in expected | training if re.fullmatch(q, n)):
                assert re.fullmatch(q, _UNIT.sub("", n)), (panel["title"], q, n)
    queries = [q for p in panels for t in p["targets"] for q in panel_queries(t["expr"])]
    for n in ("egomono4d_frames_per_second", "egomono4d_queue_depth", "egomono4d_replica_busy_fraction",
              "egomono4d_train_loss", "egomono4d_train_samples_per_s"):
        assert any(re.fullmatch(q, f"ray_{n}_1") and re.fullmatch(q, f"ray_{n}") for q in queries), n
