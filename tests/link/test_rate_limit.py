"""Token buckets and the drop audit: exact on a given time, bounded whatever the sources."""

from __future__ import annotations

import logging

import pytest

from dualtwin.errors import ConfigError
from dualtwin.link.rate_limit import DropAudit, SourceBuckets, TokenBucket


def test_a_token_bucket_allows_its_burst_then_its_rate():
    bucket = TokenBucket(rate_per_s=2.0, burst=3, now_s=0.0)
    assert [bucket.take(0.0) for _ in range(4)] == [True, True, True, False]
    assert bucket.take(0.4) is False  # 0.8 of a token
    assert bucket.take(0.5) is True
    assert [bucket.take(10.0) for _ in range(4)] == [True, True, True, False]  # never more than the burst


def test_source_buckets_limit_each_source_and_all_together_in_bounded_memory():
    buckets = SourceBuckets(
        rate_per_s=5.0, burst=5, per_source_rate_per_s=1.0, per_source_burst=2, max_sources=3, now_s=0.0
    )
    assert [buckets.take("a", 0.0) for _ in range(3)] == [True, True, False]
    assert [buckets.take("b", 0.0) for _ in range(3)] == [True, True, False]
    assert buckets.take("c", 0.0) is True
    assert buckets.take("d", 0.0) is False  # its own bucket has tokens, the global one is empty
    assert len(buckets) == 3  # "a" was forgotten to make room for "d"
    for n in range(1000):
        buckets.take(("random", n), 1.0)
    assert len(buckets) == 3


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError):
        TokenBucket(rate_per_s=0.0, burst=1, now_s=0.0)
    with pytest.raises(ConfigError):
        DropAudit(logging.getLogger("x"), every_s=0.0, max_sources=1, what="x")


def test_the_audit_logs_a_source_once_then_once_a_period_with_its_count(caplog):
    audit = DropAudit(logging.getLogger("test.audit"), every_s=1.0, max_sources=8, what="remote")
    with caplog.at_level("WARNING", logger="test.audit"):
        for i in range(30):
            audit.dropped(("10.0.0.9", 4000), i * 0.1, "not the session's peer")
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 3  # at 0 s, 1 s and 2 s
    assert "dropped 1 datagram(s) from ('10.0.0.9', 4000)" in messages[0]
    assert "dropped 10 datagram(s)" in messages[1]


def test_a_flood_from_random_sources_logs_a_bounded_number_of_lines(caplog):
    audit = DropAudit(
        logging.getLogger("test.flood"), every_s=1.0, max_sources=16, what="remote", max_lines=4
    )
    with caplog.at_level("WARNING", logger="test.flood"):
        for n in range(50_000):
            audit.dropped(("random", n), n * 1e-4, "not the session's peer")  # 10,000 a second for 5 s
    assert len(audit) == 16
    assert audit.lines_logged == len(caplog.records) <= 5 * (4 + 1)
    summaries = [r.getMessage() for r in caplog.records if "not listed" in r.getMessage()]
    assert summaries and all("from sources not listed" in m for m in summaries)
