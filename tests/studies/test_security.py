"""The embedded cluster accepts no stranger; remote schedulers are refused unless safe.

Dask messages are pickles, so whoever attaches to a scheduler runs code on its workers.  These
tests attach to the embedded cluster as a second local process would, and check that
``connect_scheduler`` refuses malformed, insecure and unreachable addresses with one line and
within its timeout.  Nothing here sends traffic beyond loopback.
"""

from __future__ import annotations

import gc
import operator
import time
import urllib.error
import urllib.request

import pytest
from distributed import Client
from distributed.security import Security

from studies import runner


@pytest.fixture(scope="module")
def embedded():
    with runner.open_client(None, n_workers=1) as (client, w, t):
        yield client


def test_embedded_cluster_is_tls_on_loopback(embedded):
    addr = embedded.scheduler.address
    assert addr.startswith("tls://127.0.0.1:")
    for w in embedded.scheduler_info()["workers"]:
        assert w.startswith("tls://127.0.0.1:")
    assert embedded.submit(operator.add, 1, 2).result() == 3


# A refused Client leaves its half-open socket to the garbage collector: collected here, under
# this test's filter, rather than as an "unraisable" warning in whichever test runs next.
@pytest.mark.filterwarnings("ignore::ResourceWarning")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("how", ["no credentials", "other certificates", "plain tcp"])
def test_a_stranger_cannot_attach(embedded, how):
    addr = embedded.scheduler.address
    kwargs = {"timeout": 3, "set_as_default": False}
    if how == "other certificates":
        kwargs["security"] = Security.temporary()
    if how == "plain tcp":
        addr = addr.replace("tls://", "tcp://")
    with pytest.raises((OSError, TypeError, ValueError)):
        c = Client(addr, **kwargs)
        try:  # Attached after all: it must not be able to run code either.
            c.run(operator.add, 1, 2)
        finally:
            c.close()
    gc.collect()


def test_http_routes_are_off(embedded):
    port = embedded.scheduler_info()["services"]["dashboard"]
    for route in ("/health", "/metrics", "/info/main/workers.html", "/proxy/1/127.0.0.1/status"):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"http://127.0.0.1:{port}{route}", timeout=5)
        assert err.value.code == 404
        err.value.close()  # the error holds the response's socket


@pytest.mark.parametrize(
    "address, kwargs, match",
    [
        ("foo", {}, "expected tls://HOST:PORT"),
        ("tcp://", {}, "expected tls://HOST:PORT"),
        ("http://127.0.0.1:8786", {}, "expected tls://HOST:PORT"),
        ("tcp://10.1.2.3:8786", {}, "plain TCP to another host"),
        ("tcp://cluster.example.org:8786", {}, "plain TCP to another host"),
        ("tls://127.0.0.1:1", {}, "TLS needs certificates"),
        ("tls://127.0.0.1:1", {"tls_ca_file": "/nonexistent/ca.pem"}, "TLS also needs"),
        ("tls://127.0.0.1:1", {"tls_ca_file": "a", "tls_cert": "b", "tls_key": "c"}, "does not"),
        ("tcp://127.0.0.1:1", {"timeout_s": 0}, "must be > 0"),
    ],
)
def test_connect_refuses_at_once(address, kwargs, match):
    t0 = time.perf_counter()
    with pytest.raises(runner.SchedulerError, match=match):
        runner.connect_scheduler(address, **kwargs)
    assert time.perf_counter() - t0 < 1.0  # refused before any connection attempt


def test_connect_unreachable_within_the_timeout():
    t0 = time.perf_counter()
    with pytest.raises(runner.SchedulerError, match="no scheduler reached within 2 s"):
        runner.connect_scheduler("tcp://127.0.0.1:1", timeout_s=2.0)
    assert time.perf_counter() - t0 < 10.0
