"""The sandbox's second layer, each OS layer proved on its own.

These tests switch the AST whitelist off (`SandboxConfig.test_only_skip_ast_check`) and reach the real
`os` module through a subclass walk, the classic escape the whitelist exists to stop; what stops the
socket, the exec and the file write then is the OS layer under test, told apart by its errno (seccomp:
EPERM; the privilege drop and the user namespace: EACCES; the network namespace: ENETUNREACH; the fd
rlimit would say EMFILE). A layer the kernel or container does not allow here is skipped with the
worker's own reason; the others still prove theirs.
"""

from __future__ import annotations

import errno
import os
import socket

import numpy as np
import pytest

from pipeline.constraints import Sandbox, SandboxConfig, parse_program

ESCAPE = '''
def _os():
    for c in ().__class__.__base__.__subclasses__():
        if c.__name__ == "_wrap_close":
            return c.__init__.__globals__

'''


def _program(body: str, name: str = "goal_x") -> str:
    lines = "\n".join("    " + line for line in body.strip("\n").splitlines())
    return ESCAPE + f"def {name}(end_effector, keypoints):\n    g = _os()\n{lines}\n"


def _run(sb: Sandbox, source: str):
    program = parse_program(source)
    kp = np.zeros((1, 2, 3))
    return sb.evaluate(program, kp[:, 0], kp, np.zeros(2, bool))


def _layers_or_skip(sb: Sandbox, *names: str) -> dict:
    layers = sb.layers
    for n in names:
        if not layers[n]["active"]:
            pytest.skip(f"layer {n} not active here: {layers[n]['detail']}")
    return layers


def _config(*layers: str) -> SandboxConfig:
    return SandboxConfig(test_only_skip_ast_check=True, test_only_os_layers=layers)


def test_every_layer_reports_whether_it_is_active():
    with Sandbox() as sb:
        layers = sb.layers
    assert list(layers) == ["ast", "drop", "net_ns", "user_ns", "seccomp", "rlimits"]
    for name, info in layers.items():
        assert isinstance(info["active"], bool) and info["detail"], name
    assert layers["ast"]["active"] and layers["rlimits"]["active"]
    if os.geteuid() == 0:
        assert layers["drop"]["active"], layers["drop"]
    else:
        assert "not started as root" in layers["drop"]["detail"]


def test_switched_off_layers_say_so():
    with Sandbox(_config()) as sb:
        layers = sb.layers
    assert not layers["ast"]["active"]
    for name in ("drop", "net_ns", "user_ns", "seccomp"):
        assert not layers[name]["active"] and "test-only" in layers[name]["detail"]


def test_the_escape_works_without_the_ast_check_and_os_layers(tmp_path):
    """The premise (and the control of the tests below): with every layer off, the program does reach
    the real `os` and does write a file."""
    marker = tmp_path / "marker"
    write = _program(f"g['open']({str(marker)!r}, g['O_WRONLY'] | g['O_CREAT'], 0o666)\nreturn 1.0", "goal_write")
    with Sandbox(_config()) as sb:
        res = _run(sb, _program("return float(g['getpid']())") + write)
    assert not res.errors and res.values[0, 0] > 1 and res.values[0, 1] == 1.0
    assert marker.exists()


@pytest.mark.timeout(30)
def test_seccomp_alone_stops_socket_exec_fork_and_write(tmp_path):
    marker = tmp_path / "marker"
    socket_body = """
ct = g['sys'].modules['ctypes']
libc = ct.CDLL(None, use_errno=True)
if libc.socket(2, 1, 0) < 0:
    raise g['__builtins__']['OSError'](ct.get_errno(), g['strerror'](ct.get_errno()))
return 0.0
"""
    source = (
        _program(socket_body, "goal_socket")
        + _program("g['execv']('/bin/true', ['/bin/true'])\nreturn 0.0", "goal_exec")
        + _program("g['fork']()\nreturn 0.0", "goal_fork")
        + _program(f"g['open']({str(marker)!r}, g['O_WRONLY'] | g['O_CREAT'], 0o666)\nreturn 0.0", "goal_write")
    )
    with Sandbox(_config("seccomp")) as sb:
        _layers_or_skip(sb, "seccomp")
        res = _run(sb, source)
        assert sb.respawns == 0  # refused, not crashed: the worker is still the same one
    for name in ("goal_socket", "goal_exec", "goal_fork", "goal_write"):
        err = res.errors[name]
        assert "refused by the sandbox's OS layer (seccomp)" in err and "[Errno 1]" in err, err
    assert np.isnan(res.values).all()
    assert not marker.exists()


@pytest.mark.timeout(30)
def test_seccomp_refusals_with_every_layer_on(tmp_path):
    """The default: all layers, AST check off; still refused, still a clear message."""
    marker = tmp_path / "marker"
    with Sandbox(SandboxConfig(test_only_skip_ast_check=True)) as sb:
        _layers_or_skip(sb, "seccomp")
        res = _run(sb, _program(f"g['open']({str(marker)!r}, g['O_WRONLY'] | g['O_CREAT'])\nreturn 0.0"))
    assert "refused by the sandbox's OS layer (seccomp)" in res.errors["goal_x"]
    assert not marker.exists()


def _nobody_uid() -> int:
    import pwd  # heavy: only this test, and only on Unix

    try:
        return pwd.getpwnam("nobody").pw_uid
    except KeyError:
        return 65534


def _free_fd() -> str:
    """Close the worker's stderr: one free fd under its RLIMIT_NOFILE, so that the layer under test decides."""
    return "g['close'](2)\n"


@pytest.mark.timeout(30)
def test_privilege_drop_alone_stops_a_write(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("not running as root: the worker has no privileges to drop")
    locked = tmp_path / "root-only"
    locked.mkdir(mode=0o700)
    marker = locked / "marker"
    body = _free_fd() + f"g['open']({str(marker)!r}, g['O_WRONLY'] | g['O_CREAT'], 0o666)\nreturn 0.0"
    uid = _program("return float(g['getuid']())", "goal_uid")
    with Sandbox(_config("drop")) as sb:
        _layers_or_skip(sb, "drop")
        res = _run(sb, _program(body) + uid)
    assert "[Errno 13]" in res.errors["goal_x"], res.errors
    assert res.values[0, 1] == _nobody_uid()
    assert not marker.exists()


@pytest.mark.timeout(30)
def test_user_namespace_alone_takes_roots_capabilities(tmp_path):
    """Root in a fresh user namespace keeps uid 0 but no capability over the host's files."""
    if os.geteuid() != 0:
        pytest.skip("not running as root: nothing for the user namespace to take away here")
    other = tmp_path / "someone-elses"
    other.mkdir(mode=0o700)
    os.chown(other, 12345, 12345)
    marker = other / "marker"
    body = _free_fd() + f"g['open']({str(marker)!r}, g['O_WRONLY'] | g['O_CREAT'], 0o666)\nreturn 0.0"
    ns = _program("return float(g['stat']('/proc/self/ns/user').st_ino)", "goal_ns")
    with Sandbox(_config("user_ns")) as sb:
        _layers_or_skip(sb, "user_ns")
        res = _run(sb, _program(body) + ns)
    assert "[Errno 13]" in res.errors["goal_x"], res.errors
    assert res.values[0, 1] != os.stat("/proc/self/ns/user").st_ino
    assert not marker.exists()


@pytest.mark.timeout(30)
def test_network_namespace_alone_stops_a_connection():
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(0.5)
    port = server.getsockname()[1]
    body = _free_fd() + f"""
s = g['__builtins__']['__import__']('socket').socket()
s.settimeout(2.0)
s.connect(('127.0.0.1', {port}))
return 0.0
"""
    ns = _program("return float(g['stat']('/proc/self/ns/net').st_ino)", "goal_ns")
    try:
        with Sandbox(_config("net_ns")) as sb:
            _layers_or_skip(sb, "net_ns")
            res = _run(sb, _program(body) + ns)
        err = res.errors["goal_x"]
        assert f"[Errno {errno.ENETUNREACH}]" in err, err
        assert res.values[0, 1] != os.stat("/proc/self/ns/net").st_ino
        with pytest.raises(socket.timeout):
            server.accept()  # nothing got through
    finally:
        server.close()


@pytest.mark.timeout(30)
def test_without_the_network_namespace_the_connection_would_work():
    """The control for the test above: the same program, no OS layers, does connect."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    body = _free_fd() + f"""
s = g['__builtins__']['__import__']('socket').socket()
s.settimeout(2.0)
s.connect(('127.0.0.1', {port}))
return 1.0
"""
    try:
        with Sandbox(_config()) as sb:
            res = _run(sb, _program(body))
        assert not res.errors and res.values[0, 0] == 1.0
    finally:
        server.close()
