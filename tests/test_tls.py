"""TLS files re-read while the server runs (server/tls.py, ``tls.reload_check_s``): renewals
served to new connections, refused replacements, the expiry warning and metrics.

Real servers on port 0 with the untrained network, real certificates from tests/_pki.py.
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
import resource
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
import yaml
from _pki import CA, principals_file
from cryptography.hazmat.primitives.asymmetric import ec

from fapc.client import AsyncClient, ServerUnavailable, SessionNotFound
from fapc.data.frame import Intrinsics
from fapc.server import MetricsConfig, ServerConfig, WorkersConfig, create_server
from fapc.server.config import AuthConfig, TlsConfig
from fapc.server.errors import StartupError
from fapc.server.tls import check_files

_INTRINSICS = Intrinsics(60.0, 60.0, 40.0, 30.0, 80, 60)


@pytest.fixture(scope="module")
def ca():
    return CA("fapc test CA")


def config(tls: TlsConfig, auth: AuthConfig | None = None) -> ServerConfig:
    return ServerConfig(host="127.0.0.1", port=0, grace_s=0.5, metrics=MetricsConfig(port=-1),
                        workers=WorkersConfig(workers=1, torch_threads=1), tls=tls,
                        auth=auth or AuthConfig())


def _replace(path, data: bytes) -> None:
    """Write as a deployment does: a new file renamed over the old one."""
    part = path.with_name(path.name + ".part")
    part.write_bytes(data)
    os.replace(part, path)


def _renew(server, key, cert, pem) -> None:
    """Replace the key and the certificate with no poll in between: one that looked at
    the new key beside the old certificate would count a refusal of its own (a real
    renewal may show one; these tests count exactly)."""
    with server.tls._polling:
        _replace(key, pem.key)
        _replace(cert, pem.cert)


async def _until(condition, timeout_s: float = 5.0) -> bool:
    """Whether ``condition()`` holds within ``timeout_s`` (looked at every 20 ms)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        await asyncio.sleep(0.02)
    return True


async def _serving(model, cert: Path, key: Path, pem) -> tuple[object, int]:
    """A server on port 0 serving ``pem`` written to ``cert`` and ``key``, re-reading
    them every 50 ms: (the server, its port)."""
    cert.write_bytes(pem.cert)
    key.write_bytes(pem.key)
    tls = TlsConfig(cert_file=str(cert), key_file=str(key), reload_check_s=0.05)
    return await create_server(config(tls), model=model, model_name="untrained")


def _days_left(server, metric: str) -> float:
    """Days from now to the Unix time a running server's gauge ``metric`` holds."""
    return (server.servicer.metrics.registry.get_sample_value(metric) - time.time()) / 86400


def _reloads(server, result: str) -> float | None:
    """``fapc_tls_reloads_total{result=...}`` of a running server (None: not exported)."""
    return server.servicer.metrics.registry.get_sample_value("fapc_tls_reloads_total",
                                                             {"result": result})


async def test_a_replaced_certificate_is_served_without_a_restart(model, ca, tmp_path, caplog):
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    first = ca.issue("localhost", server=True)
    server, port = await _serving(model, cert, key, first)
    target, renewer = f"localhost:{port}", CA("the renewing CA")
    registry = server.servicer.metrics.registry

    try:
        # exported at 0 before any reload: increase() and rate() see the first refusal
        assert (_reloads(server, "loaded"), _reloads(server, "refused")) == (0, 0)
        async with AsyncClient(target, root_certificates=ca.pem) as open_before:
            await open_before.list_sessions()
            renewed = renewer.issue("localhost", server=True, days=90)
            _renew(server, key, cert, renewed)
            assert await _until(lambda: _reloads(server, "loaded") == 1)  # the next poll
            async with AsyncClient(target, root_certificates=renewer.pem, timeout=5) as client:
                await client.list_sessions()  # a new connection: the renewed certificate
            async with AsyncClient(target, root_certificates=ca.pem, timeout=5) as client:
                with pytest.raises(ServerUnavailable):
                    await client.list_sessions()
            await open_before.list_sessions()  # an open connection keeps its handshake
            # a key that is not the certificate's (caught between two writes): refused
            with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
                _replace(key, renewer.issue("localhost", server=True).key)
                assert await _until(lambda: _reloads(server, "refused") == 1)
            async with AsyncClient(target, root_certificates=renewer.pem,
                                   timeout=5) as client:
                await client.list_sessions()  # still the renewed certificate
        assert "the changed files are refused" in caplog.text
        assert "is not the key of the certificate" in caplog.text
        assert (_reloads(server, "loaded"), _reloads(server, "refused")) == (1, 1)
        expiry = registry.get_sample_value("fapc_tls_certificate_expiry_timestamp_seconds")
        assert 89.9 < (expiry - time.time()) / 86400 < 90.1  # the renewed one's notAfter
    finally:
        await server.stop(0)


def test_a_certificate_close_to_expiry_is_warned_of(ca, tmp_path, caplog):
    from fapc.server.tls import ReloadingCredentials

    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    for days, warned in ((90, False), (3, True)):
        pem = ca.issue("localhost", server=True, days=days)
        cert.write_bytes(pem.cert)
        key.write_bytes(pem.key)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
            ReloadingCredentials(TlsConfig(cert_file=str(cert), key_file=str(key)))
        assert ("expires on" in caplog.text) == warned, (days, caplog.text)
    assert "(in 3.0 days)" in caplog.text


async def test_reload_check_s_0_serves_the_files_as_read_at_start(model, ca, tmp_path):
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    first = ca.issue("localhost", server=True)
    cert.write_bytes(first.cert)
    key.write_bytes(first.key)
    tls = TlsConfig(cert_file=str(cert), key_file=str(key), reload_check_s=0)
    server, port = await create_server(config(tls), model=model, model_name="untrained")
    try:
        renewed = CA("the renewing CA").issue("localhost", server=True)
        _replace(key, renewed.key)
        _replace(cert, renewed.cert)
        await asyncio.sleep(0.2)
        for _ in range(2):  # new connections: still the certificate read at start
            async with AsyncClient(f"localhost:{port}", root_certificates=ca.pem,
                                   timeout=5) as client:
                await client.list_sessions()
        assert _reloads(server, "loaded") == 0
    finally:
        await server.stop(0)


async def test_a_renewal_caught_mid_write_never_gives_grpc_a_key_of_another_certificate(
        model, ca, tmp_path, capfd):
    """Files renewed key first, then certificate, while new connections keep coming: every
    set the server hands gRPC is one gRPC can use (the key is its certificate's), not the
    key read before a renewal checked against the files after it."""
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    pairs = [ca.issue("localhost", server=True) for _ in range(8)]
    cert.write_bytes(pairs[0].cert)
    key.write_bytes(pairs[0].key)
    tls = TlsConfig(cert_file=str(cert), key_file=str(key), reload_check_s=0.001)
    server, port = await create_server(config(tls), model=model, model_name="untrained")
    stop = threading.Event()

    def renew() -> None:  # as fast as it can: key, then certificate, each renamed over
        for i in range(1, 10**9):
            if stop.is_set():
                return
            _replace(key, pairs[i % len(pairs)].key)
            _replace(cert, pairs[i % len(pairs)].cert)

    writer = threading.Thread(target=renew)
    writer.start()
    try:
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:  # each a new connection: gRPC takes the new set
            async with AsyncClient(f"localhost:{port}", root_certificates=ca.pem,
                                   timeout=5) as client:
                await client.list_sessions()
    finally:
        stop.set()
        writer.join()
        await server.stop(0)
    loaded = _reloads(server, "loaded")
    assert loaded and loaded > 10  # the race was run
    # gRPC logs (and otherwise ignores) a set whose key is not its certificate's
    assert "Handshaker factory creation failed" not in capfd.readouterr().err


async def test_a_renewal_is_checked_and_exported_while_no_client_connects(model, ca, tmp_path,
                                                                          caplog):
    """Clients hold their connections for hours: the files are looked at on a timer, not
    only when one connects, so the expiry metric follows a renewal and a broken one is
    logged and counted when it happens."""
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    first = ca.issue("localhost", server=True, days=3)
    server, port = await _serving(model, cert, key, first)
    registry = server.servicer.metrics.registry

    try:
        renewer = CA("the renewing CA")
        renewed = renewer.issue("localhost", server=True, days=90)
        _renew(server, key, cert, renewed)
        assert await _until(lambda: _reloads(server, "loaded") == 1)
        expiry = registry.get_sample_value("fapc_tls_certificate_expiry_timestamp_seconds")
        assert 89.9 < (expiry - time.time()) / 86400 < 90.1
        with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
            _replace(key, renewer.issue("localhost", server=True).key)  # not the cert's key
            assert await _until(lambda: _reloads(server, "refused") == 1)
        assert "is not the key of the certificate" in caplog.text
        async with AsyncClient(f"localhost:{port}", root_certificates=renewer.pem,
                               timeout=5) as client:
            await client.list_sessions()  # what was checked meanwhile is what gRPC serves
    finally:
        await server.stop(0)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file of mode 0000")
async def test_a_refused_renewal_made_readable_by_chmod_is_served(model, ca, tmp_path):
    """A renewal written with a mode the server cannot read is refused; the chmod that
    fixes it changes no content, time or inode of the file, only its change time."""
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    first = ca.issue("localhost", server=True)
    server, port = await _serving(model, cert, key, first)

    try:
        renewer = CA("the renewing CA")
        renewed = renewer.issue("localhost", server=True)
        for path, data in ((key, renewed.key), (cert, renewed.cert)):
            part = path.with_name(path.name + ".part")
            part.write_bytes(data)
            part.chmod(0o000)
            os.replace(part, path)
        assert await _until(lambda: _reloads(server, "refused") == 1)
        key.chmod(0o600)
        cert.chmod(0o644)
        assert await _until(lambda: _reloads(server, "loaded") == 1)
        async with AsyncClient(f"localhost:{port}", root_certificates=renewer.pem,
                               timeout=5) as client:
            await client.list_sessions()
        cert.chmod(0o640)  # the same content: nothing new to serve, nothing counted
        await asyncio.sleep(0.3)
        assert (_reloads(server, "loaded"), _reloads(server, "refused")) == (1, 1)
    finally:
        await server.stop(0)


async def test_mtls_verifies_clients_with_a_replaced_client_ca_bundle(model, ca, tmp_path,
                                                                     caplog):
    """Only tls.client_ca_file changes: real handshakes verify clients against the new
    bundle (the old CA's clients are refused, a client without a certificate still is),
    certificate principals keep working, and the server certificate, unchanged, is not
    warned of again."""
    cert, key, bundle = tmp_path / "server.pem", tmp_path / "server.key", tmp_path / "ca.pem"
    server_pem, old_ca, new_ca = ca.issue("localhost", server=True), CA("old"), CA("new")
    cert.write_bytes(server_pem.cert)
    key.write_bytes(server_pem.key)
    bundle.write_bytes(old_ca.pem)
    tls = TlsConfig(cert_file=str(cert), key_file=str(key), client_ca_file=str(bundle),
                    reload_check_s=0.05)
    auth = AuthConfig(principals_file=principals_file(tmp_path), cert_principals=True)
    with caplog.at_level(logging.INFO, logger="fapc.server.tls"):
        server, port = await create_server(config(tls, auth), model=model,
                                           model_name="untrained")
    target = f"localhost:{port}"

    def client(pem, **kw) -> AsyncClient:
        return AsyncClient(target, root_certificates=ca.pem, timeout=5, **kw,
                           **({} if pem is None else {"certificate_chain": pem.cert,
                                                      "private_key": pem.key}))

    try:
        old_carol, new_carol, new_bob = (old_ca.issue("carol"), new_ca.issue("carol"),
                                         new_ca.issue("bob-laptop"))
        async with client(old_carol) as carol:
            session = await carol.create_session(_INTRINSICS)
        with caplog.at_level(logging.INFO, logger="fapc.server.tls"):
            _replace(bundle, new_ca.pem)
            assert await _until(lambda: _reloads(server, "loaded") == 1)
        async with client(new_carol) as carol:  # the same CN, the same principal
            assert [s.id for s in await carol.list_sessions()] == [session.id]
        async with client(new_bob) as bob:  # bob-laptop maps to bob in the principals file
            with pytest.raises(SessionNotFound):
                await bob.get_session(session)
        for pem in (old_carol, None):
            async with client(pem) as refused:
                with pytest.raises(ServerUnavailable):
                    await refused.list_sessions()
    finally:
        await server.stop(0)
    assert "new client CA bundle" in caplog.text
    assert caplog.text.count(f"{cert}' expires on") == 1, caplog.text  # at start only
    # each bundle's CA (a day left) is warned of: the first at start, the new one when read
    assert caplog.text.count(f"{bundle}' holds a CA that expires on") == 2, caplog.text


def _write_secret_volume(volume, version: str, files: dict[str, bytes]) -> None:
    """What the kubelet does to a secret volume (cert-manager renewed the secret): the
    files in a new ``..<version>`` folder, the ``..data`` link swapped to it by a rename,
    ``tls.crt -> ..data/tls.crt`` links made once, the old folder removed."""
    folder = volume / f"..{version}"
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(data)
    old = os.readlink(volume / "..data") if (volume / "..data").exists() else None
    os.symlink(folder.name, volume / "..data_tmp")
    os.replace(volume / "..data_tmp", volume / "..data")
    for name in files:
        if not (volume / name).is_symlink():
            os.symlink(f"..data/{name}", volume / name)
    if old is not None:
        shutil.rmtree(volume / old)


async def test_a_kubernetes_secret_volume_renewal_is_served(model, ca, tmp_path):
    volume, renewer = tmp_path / "tls", CA("cert-manager's issuer")
    volume.mkdir()
    first, renewed = ca.issue("localhost", server=True), renewer.issue("localhost", server=True)
    _write_secret_volume(volume, "2026_01", {"tls.crt": first.cert, "tls.key": first.key})
    tls = TlsConfig(cert_file=str(volume / "tls.crt"), key_file=str(volume / "tls.key"),
                    reload_check_s=0.05)
    server, port = await create_server(config(tls), model=model, model_name="untrained")
    try:
        _write_secret_volume(volume, "2026_02", {"tls.crt": renewed.cert, "tls.key": renewed.key})
        assert await _until(lambda: _reloads(server, "loaded") == 1)
        async with AsyncClient(f"localhost:{port}", root_certificates=renewer.pem,
                               timeout=5) as client:
            await client.list_sessions()
        assert _reloads(server, "refused") == 0
    finally:
        await server.stop(0)


async def test_a_key_grpc_cannot_serve_is_refused_at_start_and_at_a_reload(model, ca,
                                                                          tmp_path, caplog):
    """A brainpool key (enterprise CAs issue them): OpenSSL, which checks the files, takes
    it; gRPC's BoringSSL does not. At start that was a port that 'cannot listen'; at a
    reload gRPC kept the old certificate while the new one was logged, counted and
    exported as served (its notAfter: no expiry alert until the old one expired)."""
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    brainpool = ca.issue("localhost", server=True, days=60, curve=ec.BrainpoolP256R1())
    cert.write_bytes(brainpool.cert)
    key.write_bytes(brainpool.key)
    tls = TlsConfig(cert_file=str(cert), key_file=str(key), reload_check_s=0.05)
    with pytest.raises(StartupError, match="gRPC cannot serve"):
        await create_server(config(tls), model=model, model_name="untrained")
    first = ca.issue("localhost", server=True, days=5)
    cert.write_bytes(first.cert)
    key.write_bytes(first.key)
    server, port = await create_server(config(tls), model=model, model_name="untrained")
    registry = server.servicer.metrics.registry
    try:
        with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
            _renew(server, key, cert, brainpool)
            assert await _until(lambda: _reloads(server, "refused") == 1)
        assert "gRPC cannot serve" in caplog.text
        expiry = registry.get_sample_value("fapc_tls_certificate_expiry_timestamp_seconds")
        assert 4.9 < (expiry - time.time()) / 86400 < 5.1  # what gRPC serves
        async with AsyncClient(f"localhost:{port}", root_certificates=ca.pem,
                               timeout=5) as client:
            await client.list_sessions()
    finally:
        await server.stop(0)


def test_checking_the_files_leaves_no_socket_open(ca, tmp_path):
    """The check that gRPC can serve a set bound a port it never started, and ``stop``
    left that socket open: one more file descriptor at every start and every reload."""
    from fapc.server.tls import load_files

    pem = ca.issue("localhost", server=True)
    (tmp_path / "s.pem").write_bytes(pem.cert)
    (tmp_path / "s.key").write_bytes(pem.key)
    config = TlsConfig(cert_file=str(tmp_path / "s.pem"), key_file=str(tmp_path / "s.key"))
    load_files(config)  # gRPC's own first-use descriptors
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(30):
        load_files(config)
    assert len(os.listdir("/proc/self/fd")) - before < 5  # 30 when each check leaks one


def test_a_check_with_nowhere_to_stage_is_a_refusal_not_a_traceback(ca, tmp_path,
                                                                   monkeypatch, caplog):
    """An OSError from the check (no usable temporary folder) got past the reload's
    handler: a traceback every poll, never counted as refused."""
    import fapc.server.tls as tls_module

    pem = ca.issue("localhost", server=True)
    cert, key = tmp_path / "s.pem", tmp_path / "s.key"
    cert.write_bytes(pem.cert)
    key.write_bytes(pem.key)
    results = []
    creds = tls_module.ReloadingCredentials(TlsConfig(cert_file=str(cert), key_file=str(key)),
                                            on_result=results.append)
    renewed = ca.issue("localhost", server=True)
    key.write_bytes(renewed.key)
    cert.write_bytes(renewed.cert)

    def nowhere(*args, **kwargs):
        raise FileNotFoundError("No usable temporary directory found")

    monkeypatch.setattr(tls_module, "load_files", nowhere)
    with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
        creds.poll()
        creds.poll()  # the same files: not refused again
    assert results == ["refused"]
    assert "the changed files are refused" in caplog.text and "Traceback" not in caplog.text


async def test_a_key_of_another_type_than_the_certificate_is_refused_as_not_its_key(
        model, ca, tmp_path, caplog):
    """A renewal that moves from RSA to ECDSA (cert-manager's privateKey.algorithm), its
    key written before its certificate and caught in between: the EC key beside the RSA
    certificate is refused as not the certificate's key (OpenSSL says 'no certificate
    assigned', which read as a key it cannot use), and the pair is served once complete."""
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    first = ca.issue("localhost", server=True, rsa_bits=2048)
    server, port = await _serving(model, cert, key, first)
    renewer = CA("the renewing CA")
    renewed = renewer.issue("localhost", server=True)  # ECDSA P-256
    try:
        with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
            _replace(key, renewed.key)
            assert await _until(lambda: _reloads(server, "refused") == 1)
        assert "is not the key of the certificate" in caplog.text, caplog.text
        assert "OpenSSL can use" not in caplog.text
        _replace(cert, renewed.cert)
        assert await _until(lambda: _reloads(server, "loaded") == 1)
        async with AsyncClient(f"localhost:{port}", root_certificates=renewer.pem,
                               timeout=5) as client:
            await client.list_sessions()
    finally:
        await server.stop(0)


@pytest.mark.skipif(shutil.which("promtool") is None, reason="needs promtool (Prometheus)")
def test_the_documented_reload_alert_fires_on_a_refusal_that_no_load_followed(tmp_path):
    """docs/security.md's alert on fapc_tls_reloads_total, evaluated by Prometheus itself:
    it fires where a refusal was not followed by a load, and not where one was. Its two
    sides differ in their result label, which ``and`` matches on unless told otherwise."""
    doc = (Path(__file__).parents[1] / "docs" / "security.md").read_text()
    expr = " ".join(re.search(r"`(increase\(fapc_tls_reloads_total[^`]*)`", doc).group(1)
                    .split())
    (tmp_path / "rules.yml").write_text(yaml.safe_dump({"groups": [
        {"name": "tls", "rules": [{"alert": "TlsRenewalRefused", "expr": expr}]}]}))
    series = {"stuck": ("0 0 1 1 1 1", "0 0 0 0 0 0"), "renewed": ("0 0 1 1 1 1",
                                                                   "0 0 0 1 1 1")}
    (tmp_path / "test.yml").write_text(yaml.safe_dump({
        "rule_files": ["rules.yml"], "evaluation_interval": "1m",
        "tests": [{"interval": "1m", "input_series": [
            {"series": f'fapc_tls_reloads_total{{result="{result}",instance="{name}"}}',
             "values": values[i]}
            for name, values in series.items() for i, result in enumerate(("refused",
                                                                           "loaded"))],
            "alert_rule_test": [{"eval_time": "5m", "alertname": "TlsRenewalRefused",
                                 "exp_alerts": [{"exp_labels": {"result": "refused",
                                                                "instance": "stuck"}}]}]}]}))
    run = subprocess.run(["promtool", "test", "rules", "test.yml"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, (expr, run.stdout, run.stderr)


async def test_an_intermediate_that_expires_first_is_the_expiry_warned_of_and_exported(
        model, ca, tmp_path, caplog):
    """A chain whose intermediate CA expires before the server certificate: handshakes
    fail when the intermediate does, so that is the date the warning and
    fapc_tls_certificate_expiry_timestamp_seconds give, at start and after a renewal."""
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    first = ca.issue("localhost", server=True, days=90)
    server, port = await _serving(model, cert, key, first)

    def days_left() -> float:
        return _days_left(server, "fapc_tls_certificate_expiry_timestamp_seconds")

    try:
        assert 89.9 < days_left() < 90.1
        intermediate = CA("an intermediate CA", parent=ca, days=3)
        renewed = intermediate.issue("localhost", server=True, days=90)
        with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
            _renew(server, key, cert, type(renewed)(renewed.cert + intermediate.pem,
                                                    renewed.key))
            assert await _until(lambda: _reloads(server, "loaded") == 1)
        async with AsyncClient(f"localhost:{port}", root_certificates=ca.pem,
                               timeout=5) as client:
            await client.list_sessions()  # the root alone verifies: the chain is served
        assert 2.9 < days_left() < 3.1
        assert "(in 3.0 days" in caplog.text, caplog.text
    finally:
        await server.stop(0)


@pytest.mark.parametrize("matched", [True, False], ids=["renewal", "mismatched-pair"])
async def test_a_renewal_refused_for_want_of_file_descriptors_is_checked_again(
        model, ca, tmp_path, caplog, matched):
    """A check that fails for a cause outside the files (the process at its limit of open
    files, as a busy server can be) refused the renewal until the files changed again,
    which for cert-manager is the next renewal, after the served certificate expired. It
    is tried again at the next poll: the renewal is served, a mismatched pair is refused
    for what it is; counted once either way."""
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    first = ca.issue("localhost", server=True)
    server, port = await _serving(model, cert, key, first)
    renewer = CA("the renewing CA")
    renewed = renewer.issue("localhost", server=True)
    limits = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
            with server.tls._polling:  # no poll until the limit is down
                _replace(key, renewed.key if matched else renewer.issue("x").key)
                _replace(cert, renewed.cert)
                resource.setrlimit(resource.RLIMIT_NOFILE, (1, limits[1]))
            try:
                refused = await _until(lambda: _reloads(server, "refused") == 1)
                await asyncio.sleep(0.2)  # polls meanwhile: tried again, not warned again
            finally:
                resource.setrlimit(resource.RLIMIT_NOFILE, limits)
            assert refused and caplog.text.count("Too many open files") == 1, caplog.text
            if matched:
                assert await _until(lambda: _reloads(server, "loaded") == 1)  # same files
            else:
                assert await _until(lambda: "is not the key of the certificate" in caplog.text)
        async with AsyncClient(f"localhost:{port}", timeout=5,
                               root_certificates=renewer.pem if matched else ca.pem) as client:
            await client.list_sessions()
        assert _reloads(server, "refused") == 1
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, limits)
        await server.stop(0)


async def test_the_client_ca_that_expires_first_is_warned_of_and_exported(model, ca, tmp_path,
                                                                          caplog):
    """mTLS: when a CA of tls.client_ca_file expires, every client it signed is refused.
    Its date is exported (fapc_tls_client_ca_expiry_timestamp_seconds) and warned of, and
    a bundle without it, replaced in place of the old one, moves both on."""
    cert, key, bundle = tmp_path / "server.pem", tmp_path / "server.key", tmp_path / "ca.pem"
    served = ca.issue("localhost", server=True, days=90)
    cert.write_bytes(served.cert)
    key.write_bytes(served.key)
    short, long = CA("a CA near its end", days=3), CA("its successor", days=400)
    bundle.write_bytes(short.pem + long.pem)
    tls = TlsConfig(cert_file=str(cert), key_file=str(key), client_ca_file=str(bundle),
                    reload_check_s=0.05)
    with caplog.at_level(logging.WARNING, logger="fapc.server.tls"):
        server, port = await create_server(config(tls), model=model, model_name="untrained")

    def days_left() -> float:
        return _days_left(server, "fapc_tls_client_ca_expiry_timestamp_seconds")

    try:
        assert 2.9 < days_left() < 3.1
        warned = [r.getMessage() for r in caplog.records if "client_ca_file" in r.getMessage()]
        assert len(warned) == 1 and "(in 3.0 days)" in warned[0] and str(bundle) in warned[0]
        assert not any("tls.cert_file" in r.getMessage() for r in caplog.records)  # 90 days
        _replace(bundle, long.pem)
        assert await _until(lambda: _reloads(server, "loaded") == 1)
        assert 399.9 < days_left() < 400.1
        client = long.issue("carol")
        async with AsyncClient(f"localhost:{port}", root_certificates=ca.pem, timeout=5,
                               certificate_chain=client.cert, private_key=client.key) as c:
            await c.list_sessions()  # the successor's clients are verified
    finally:
        await server.stop(0)


async def test_a_server_without_client_certificates_exports_no_client_ca_expiry(model, ca,
                                                                               tmp_path):
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    served = ca.issue("localhost", server=True)
    cert.write_bytes(served.cert)
    key.write_bytes(served.key)
    server, _ = await create_server(config(TlsConfig(cert_file=str(cert), key_file=str(key))),
                                    model=model, model_name="untrained")
    try:
        registry = server.servicer.metrics.registry
        assert registry.get_sample_value("fapc_tls_certificate_expiry_timestamp_seconds")
        assert registry.get_sample_value(
            "fapc_tls_client_ca_expiry_timestamp_seconds") is None
    finally:
        await server.stop(0)


@pytest.mark.parametrize("keys, hint", [(1, False), (2, True)])
def test_a_key_file_of_several_keys_says_the_first_is_the_one_used(ca, keys, hint):
    """A key file that holds the certificate's key after another (two renewals appended to
    one file) is refused as not the certificate's key; saying it holds several, and that
    the first is used, points at the fix."""
    served, other = ca.issue("localhost", server=True), ca.issue("localhost", server=True)
    key = other.key + (served.key if keys == 2 else b"")
    tls = TlsConfig(cert_file="server.pem", key_file="server.key")
    with pytest.raises(ValueError, match=r"'server\.key' is not the key of the certificate") as e:
        check_files(tls, key, served.cert, None)
    assert ("(it holds 2 private keys; the first is used)" in str(e.value)) == hint
