"""The server's one typed config: defaults <- YAML <- FAPC_* environment <- flags."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import fields, is_dataclass

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fapc.server import ServerConfig, load_config
from fapc.server.__main__ import main
from fapc.server.auth import parse_principals
from fapc.server.config import AuthConfig
from fapc.server.config_load import env_settings, parse_overrides, unknown_env


def _float_settings() -> list[str]:
    """Every float setting of ServerConfig, dotted (limits.idle_timeout_s, grace_s, ...)."""
    out = []
    for f in fields(ServerConfig):
        value = getattr(ServerConfig(), f.name)
        if is_dataclass(value):
            out += [f"{f.name}.{sub.name}" for sub in fields(value)
                    if isinstance(getattr(value, sub.name), float)]
        elif isinstance(value, float):
            out.append(f.name)
    return out


def test_defaults_are_valid_and_pool_fits_the_cores():
    config = load_config(env={})
    assert config == ServerConfig()
    assert config.pool_sizes(cores=8) == (8, 1)
    custom = load_config(env={}, overrides={"workers.workers": "2"})
    assert custom.pool_sizes(cores=8) == (2, 4)  # workers x threads == cores
    assert load_config(env={}, overrides={"workers.workers": "4"}).pool_sizes(cores=2) == (4, 1)


def test_yaml_then_env_then_overrides(tmp_path):
    path = tmp_path / "server.yaml"
    path.write_text("port: 6000\nlimits:\n  max_sessions: 3\n  idle_timeout_s: 12\n"
                    "model:\n  weights: untrained\n")
    env = {"FAPC_LIMITS_MAX_SESSIONS": "5", "FAPC_LOG_FORMAT": "text", "HOME": "/x",
           "FAPC_UNRELATED": "ignored"}
    config = load_config(path, env=env, overrides={"limits.idle_timeout_s": "7.5"})
    assert config.port == 6000  # YAML
    assert config.limits.max_sessions == 5  # environment beats YAML
    assert config.limits.idle_timeout_s == 7.5  # flags beat both
    assert config.log_format == "text" and config.model.weights == "untrained"
    assert isinstance(config.limits.idle_timeout_s, float)


@pytest.mark.parametrize("source,match", [
    ({"limits.max_session": "3"}, "unknown setting 'limits.max_session'"),
    ({"limits.max_sessions": "many"}, "limits.max_sessions: cannot read 'many' as int"),
    ({"limits.max_sessions": "0"}, "limits.max_sessions must be >= 1"),
    ({"limits.max_observers": "-1"}, "limits.max_observers must be >= 0"),
    ({"limits": "3"}, "limits must be a mapping of settings, got 3"),
    ({"log_format": "xml"}, r"log_format must be one of \('json', 'text'\), got 'xml'"),
    ({"port": "70000"}, "port must be in 0..65535"),
    ({"segmenter.label_render": "raytrace"}, r"segmenter\.render must be one of \('surface', "),
    ({"segmenter.render": "raytrace"}, r"segmenter\.render must be one of \('surface', 'spl"),
    ({"segmenter.fusion_f2f": "maybe"}, "segmenter.fusion_f2f: cannot read 'maybe' as bool"),
    ({"segmenter.intrinsics": "{fx: 1}"}, r"segmenter\.intrinsics: needs fy, cx, cy, width"),
    ({"segmenter.world_up": "[0, 0, 1]"}, r"segmenter\.world_up: set by each session"),
    ({"segmenter.pixel_sampling": "nearest"}, "segmenter.pixel_sampling must be one of"),
    ({"segmenter.neighbourhood": "knn"}, "segmenter.neighbourhood must be one of"),
    ({"snapshots.store": "redis", "snapshots.ttl_s": "300"},
     r"snapshots.ttl_s \(300\) must be above limits.idle_timeout_s \(300\), or 0"),
    # each of these was accepted, then crashed the start with a traceback
    ({"metrics.port": "70000"}, r"metrics\.port must be in 0\.\.65535, or -1 \(off\)"),
    ({"metrics.port": "-2"}, r"metrics\.port must be in 0\.\.65535, or -1"),
    ({"limits.max_message_bytes": str(2**32)},
     r"limits\.max_message_bytes must be at most 2147483647"),
    ({"log_level": "VERBOSE"}, "log_level must be one of DEBUG, INFO, WARNING, ERROR"),
    ({"limits": "3", "limits.max_sessions": "8"},
     "limits: is set to '3' and also has fields set"),
    ({"limits.max_sessions": "8", "limits": "3"},
     "limits: is set to '3' and also has fields set"),
    # accepted, then every CreateSession failed, or no call could ever authenticate
    ({"segmenter.points_per_frame": "100000"}, r"segmenter\.points_per_frame \(100000\) must "
                                               r"be at most limits\.max_points_per_frame"),
    ({"segmenter.points_per_frame": "0"}, r"segmenter\.points_per_frame must be >= 1"),
    ({"segmenter.min_depth": "-5"}, r"segmenter\.min_depth and max_depth: need 0 <= "
                                    r"min_depth < max_depth, got -5 and 10"),
    ({"segmenter.min_depth": "5", "segmenter.max_depth": "5"}, "got 5 and 5"),
    ({"auth.cert_principals": "true"}, r"auth\.cert_principals: needs tls\.client_ca_file"),
    ({"auth.cert_principals": "true", "tls.cert_file": "s.pem", "tls.key_file": "s.key"},
     r"auth\.cert_principals: needs tls\.client_ca_file"),
    ({"tls.reload_check_s": "-1"}, r"tls\.reload_check_s must be a finite number >= 0, got -1"),
    ({"model.runtime": "tensorrt"}, r"model\.runtime must be one of \('auto', 'torch', "
                                    r"'onnxruntime', 'openvino'\), got 'tensorrt'"),
    ({"model.batch_wait_ms": "nan"}, r"model\.batch_wait_ms must be a finite number >= 0"),
])
def test_bad_settings_name_the_key(source, match):
    with pytest.raises(ValueError, match=match):
        load_config(env={}, overrides=source)


def test_the_segmenter_section_is_the_segmenters_own_config(tmp_path):
    """Every SegmenterConfig field is a session default (label_render, the name before
    SegmenterConfig's render, still reads), and it reaches the sessions' segmenters."""
    from fapc.data.frame import Intrinsics
    from fapc.pipeline import SegmenterConfig
    from fapc.server.session_config import segmenter_config
    from fapc.v1 import service_pb2 as pb
    from fapc.v1 import types_pb2 as tpb

    path = tmp_path / "server.yaml"
    path.write_text("segmenter: {label_render: splat, fusion_2d3d: false, seed: 3}\n")
    config = load_config(path, env={})
    assert config.segmenter == SegmenterConfig(render="splat", fusion_2d3d=False, seed=3)
    for name in ("FAPC_SEGMENTER_LABEL_RENDER", "FAPC_SEGMENTER_RENDER"):
        assert load_config(env={name: "splat"}).segmenter.render == "splat"
        assert unknown_env({name: "splat"}) == {}
    session = pb.SessionConfig(points_per_frame=100, min_depth=0.2, max_depth=5, max_points=9,
                               camera_axes=tpb.CAMERA_AXES_OPENCV)
    seg = segmenter_config(session, Intrinsics(50, 50, 15.5, 11.5, 32, 24), config)
    assert (seg.render, seg.fusion_2d3d, seg.seed, seg.points_per_frame) == ("splat", False,
                                                                             3, 100)
    with pytest.raises(ValueError, match=r"label_render is the old name of segmenter\.render"):
        load_config(env={}, overrides={"segmenter.label_render": "splat",
                                       "segmenter.render": "surface"})


def test_reading_the_config_loads_no_torch():
    """The segmenter section is SegmenterConfig: its package imported torch (2 s) with it."""
    code = ("import sys\nfrom fapc.server.config_load import load_config\n"
            "load_config(env={}, overrides={'segmenter.render': 'splat'})\n"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"


def test_the_runtime_choices_are_the_models():
    """server/config.py spells model.runtime's choices (importing fapc.model loads torch)."""
    from fapc.config import choices
    from fapc.model.runtime import RUNTIMES
    from fapc.server.config import Runtime

    assert choices(Runtime) == RUNTIMES


def test_every_float_setting_is_checked():
    assert {"limits.idle_timeout_s", "grace_s", "auth.max_fps", "auth.burst_s",
            "snapshots.every_s", "snapshots.fence_check_s", "snapshots.ttl_s",
            "segmenter.min_depth"} <= set(_float_settings())


@pytest.mark.parametrize("key", _float_settings())
@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "NaN"])
def test_nan_and_infinity_are_refused_by_name(key, value):
    """NaN passed every range check: idle_timeout_s=nan never expired a session,
    auth.max_fps=nan turned the rate limit off."""
    # its range too, if it has one: "limits.idle_timeout_s must be a finite number > 0"
    with pytest.raises(ValueError, match=rf"^{key} must be a finite number( [>=]+ 0)?, got "):
        load_config(env={}, overrides={key: value})


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), True, "3", -1])
def test_principal_limits_must_be_finite_numbers(bad):
    entry = {"token_sha256": ["a" * 64], "max_fps": bad}
    with pytest.raises(ValueError, match=r"principals\.alice\.max_fps must be a finite number"):
        parse_principals({"principals": {"alice": entry}}, AuthConfig())


def test_the_edges_of_the_ranges_are_accepted():
    config = load_config(env={"FAPC_LOG_LEVEL": "debug"}, overrides={
        "metrics.port": "-1", "limits.max_message_bytes": str(2**31 - 1)})
    assert config.metrics.port == -1 and config.limits.max_message_bytes == 2**31 - 1
    assert config.log_level == "debug"
    assert load_config(env={}, overrides={"metrics.port": "65535"}).metrics.port == 65535
    with pytest.raises(ValueError, match="log_level must be one of"):
        load_config(env={"FAPC_LOG_LEVEL": "verbose"})


def test_a_config_file_that_is_not_yaml_names_the_line(tmp_path, capsys):
    path = tmp_path / "server.yaml"
    path.write_text("limits:\n  max_sessions: [8\n")
    with pytest.raises(ValueError, match=rf"--config {path}: not valid YAML: line 3, column 1: "
                                         r"expected ',' or '\]'.*from line 2, column 17"):
        load_config(path, env={})
    path.write_text("port: 1\nlimits: max_sessions: 3\n")
    assert main(["--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"fapc-server: --config {path}: not valid YAML: line 2, column 21")
    assert len(err.splitlines()) == 1
    assert main(["--config", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml: cannot read: No such file or directory" in capsys.readouterr().err


def test_cli_refuses_a_log_level_or_ports_out_of_range(capsys):
    for argv, match in ((["--log-level", "VERBOSE"], "log_level must be one of"),
                        (["--metrics-port", "70000"], "metrics.port must be in 0..65535"),
                        (["--set", "limits=3", "--set", "limits.max_sessions=8"],
                         "limits: is set to '3'")):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("fapc-server: ") and match in err and len(err.splitlines()) == 1


def test_rules_across_settings_hold_for_the_merged_sources(tmp_path):
    """Each source alone may break a rule that the result keeps (the file asks for more
    points than the default limit, a flag raises the limit)."""
    path = tmp_path / "server.yaml"
    path.write_text("segmenter: {points_per_frame: 20000, min_depth: 12}\n"
                    "auth: {cert_principals: true}\n"
                    "tls: {cert_file: s.pem, key_file: s.key}\n")
    config = load_config(path, env={"FAPC_TLS_CLIENT_CA_FILE": "ca.pem",
                                    "FAPC_SEGMENTER_MAX_DEPTH": "20"},
                         overrides={"limits.max_points_per_frame": "32768"})
    assert (config.segmenter.points_per_frame, config.limits.max_points_per_frame) == (
        20000, 32768)
    assert config.auth.cert_principals and config.tls.client_ca_file == "ca.pem"
    assert (config.segmenter.min_depth, config.segmenter.max_depth) == (12, 20)
    with pytest.raises(ValueError, match="min_depth < max_depth, got 12 and 10"):
        load_config(path, env={"FAPC_TLS_CLIENT_CA_FILE": "ca.pem"})  # no max_depth
    path.write_text("limits: {max_sessions: 3}\n")
    with pytest.raises(ValueError, match="limits: a section of settings in one source, a "
                                         "value in another"):
        load_config(path, env={}, overrides={"limits": "3"})


@pytest.mark.parametrize("text, match", [
    ("limits:\n  max_sessions: true\n", r"limits\.max_sessions must be an integer, got True"),
    ("grace_s: false\n", r"grace_s must be a number, got False"),
    ("host: {a: 1}\n", r"host must be a string, got \{'a': 1\}"),
    ("host: [a, b]\n", r"host must be a string, got \['a', 'b'\]"),
    ("model:\n  weights:\n", r"model\.weights: no value given"),
])
def test_yaml_values_of_the_wrong_kind_are_refused(tmp_path, text, match):
    """YAML's true became 1, a mapping became its repr, an empty value the text 'None'."""
    path = tmp_path / "server.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_config(path, env={})


def test_yaml_scalars_still_read_as_the_field_type(tmp_path):
    path = tmp_path / "server.yaml"
    path.write_text("port: 6000\ngrace_s: 3\nmodel: {weights: '', seed: 7.0}\n"
                    "snapshots: {keep_on_close: yes}\nauth: {cert_principals: false}\n")
    config = load_config(path, env={})
    assert (config.port, config.grace_s, config.model.weights, config.model.seed) == (
        6000, 3.0, "", 7)
    assert config.snapshots.keep_on_close and not config.auth.cert_principals


def test_a_redis_ttl_must_outlive_an_idle_session():
    """Its epoch record would expire before the idle session's final snapshot."""
    redis = {"snapshots.store": "redis", "limits.idle_timeout_s": "60"}
    assert load_config(env={}, overrides=redis | {"snapshots.ttl_s": "61"}).snapshots.ttl_s == 61
    assert load_config(env={}, overrides=redis | {"snapshots.ttl_s": "0"}).snapshots.ttl_s == 0
    with pytest.raises(ValueError, match=r"must be above limits\.idle_timeout_s \(60\)"):
        load_config(env={}, overrides=redis | {"snapshots.ttl_s": "60"})


@pytest.mark.parametrize("every_frames, every_s, refused", [
    ("30", "0", False), ("0", "600", False), ("0", "0", True), ("0", "3600", True),
])
def test_a_redis_ttl_needs_snapshots_while_a_stream_runs(every_frames, every_s, refused):
    """Never written while it streams (or less often than the TTL), a session's epoch
    record expires under it, and the drain's snapshot is refused: the session is lost."""
    settings = {"snapshots.store": "redis", "snapshots.ttl_s": "3600",
                "snapshots.every_frames": every_frames, "snapshots.every_s": every_s}
    if refused:
        with pytest.raises(ValueError, match=r"snapshots\.ttl_s \(3600\) needs snapshots "
                           rf"while a stream runs: .*every_s {every_s}\)"):
            load_config(env={}, overrides=settings)
    else:
        assert load_config(env={}, overrides=settings).snapshots.ttl_s == 3600


def test_env_names_and_override_syntax():
    assert env_settings({"FAPC_PORT": "1", "FAPC_METRICS_PORT": "-1"}) == {
        "port": "1", "metrics.port": "-1"}
    assert parse_overrides(["a.b=1", "c= x"]) == {"a.b": "1", "c": " x"}
    with pytest.raises(ValueError, match=r"section\.field=value"):
        parse_overrides(["novalue"])


def test_unknown_fapc_variables_are_named_with_the_closest_setting():
    env = {"FAPC_LIMITS_MAX_SESION": "2", "FAPC_TLS_CERT": "s.pem", "FAPC_WHATEVER": "1",
           "FAPC_PORT": "1", "HOME": "/x",
           # other programs' variables: the client CLIs, docker/healthcheck.py, compose, tests
           "FAPC_TOKEN": "t", "FAPC_HEALTHCHECK_TLS_CA": "ca.pem", "FAPC_IMAGE": "i",
           "FAPC_PROXY_PORT": "1", "FAPC_TEST_REDIS_URL": "redis://x"}
    assert unknown_env(env) == {"FAPC_LIMITS_MAX_SESION": "FAPC_LIMITS_MAX_SESSIONS",
                                "FAPC_TLS_CERT": "FAPC_TLS_CERT_FILE", "FAPC_WHATEVER": None}
    assert load_config(env=env).limits.max_sessions == 16  # ignored, not an error


def test_fapc_server_warns_of_an_unknown_fapc_variable(tmp_path):
    env = {**os.environ, "FAPC_LIMITS_MAX_SESION": "2", "FAPC_TOKEN": "secret-token",
           "FAPC_HEALTHCHECK_TLS_CA": "ca.pem"}
    proc = subprocess.run(
        [sys.executable, "-m", "fapc.server", "--port", "0", "--metrics-port", "-1",
         "--weights", str(tmp_path / "nope.pt")], capture_output=True, text=True, timeout=120,
        env=env)
    assert proc.returncode == 1
    events = [json.loads(line) for line in proc.stderr.splitlines() if line.startswith("{")]
    warnings = [e for e in events if e["level"] == "WARNING"]
    assert [e["variable"] for e in warnings] == ["FAPC_LIMITS_MAX_SESION"]
    assert warnings[0]["msg"] == ("environment variable FAPC_LIMITS_MAX_SESION is not a "
                                  "setting; ignored (did you mean FAPC_LIMITS_MAX_SESSIONS?)")
    assert "secret-token" not in proc.stderr


def test_cli_rejects_a_bad_setting_before_loading_anything(capsys):
    assert main(["--set", "limits.max_sessions=-3"]) == 2
    assert "limits.max_sessions must be >= 1" in capsys.readouterr().err
    assert main(["--runtime", "tensorrt"]) == 2
    assert "model.runtime must be one of" in capsys.readouterr().err


def test_cli_help_lists_the_flags():
    out = subprocess.run([sys.executable, "-m", "fapc.server", "--help"], capture_output=True,
                         text=True, check=True).stdout
    assert "--config" in out and "--set KEY=VALUE" in out and "--metrics-port" in out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_fapc_server_process_serves_then_drains_on_sigterm():
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "fapc.server", "--host", "127.0.0.1", "--port", str(port),
         "--weights", "untrained", "--metrics-port", "-1", "--grace", "1"],
        stderr=subprocess.PIPE, text=True)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            deadline = time.monotonic() + 60
            status = None
            while time.monotonic() < deadline and proc.poll() is None:
                try:
                    status = stub.Check(health_pb2.HealthCheckRequest(), timeout=1).status
                    if status == health_pb2.HealthCheckResponse.SERVING:
                        break
                except grpc.RpcError:
                    time.sleep(0.2)
            assert status == health_pb2.HealthCheckResponse.SERVING
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    events = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    messages = [e["msg"] for e in events]
    assert "server ready" in messages and "server stopped" in messages
    ready = events[messages.index("server ready")]
    assert ready["port"] == port and ready["model"] == "untrained" and ready["level"] == "INFO"


def test_fapc_server_without_weights_exits_with_a_clear_message(tmp_path):
    missing = tmp_path / "nope.pt"
    proc = subprocess.run(
        [sys.executable, "-m", "fapc.server", "--port", "0", "--metrics-port", "-1",
         "--weights", str(missing), "--log-format", "text"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr  # rc 1: a crash's too
    assert "nope.pt: no such file" in proc.stderr and "(see --weights" in proc.stderr
