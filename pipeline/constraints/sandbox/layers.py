"""The sandbox worker's OS layers: a privilege drop, new namespaces and a seccomp filter.

Worker side (loaded flat by `worker.py`; it imports only the standard library and `pyseccomp`). The AST
whitelist and the restricted namespaces are the first layer; these are the second, so that code that
got past the first still cannot open a socket, start a program or write a file. `install` puts them in
place once, at start-up, after the worker has imported everything it needs and before it reads any
request, and returns what is active and, where a layer is not, why; the worker sends that to the
parent with its `ready`.

Order, and why:
1. `net_ns`: a new network namespace (only a loopback that is down: no network at all). Made while
   still root (`unshare(CLONE_NEWNET)` needs CAP_SYS_ADMIN), so that it works where unprivileged user
   namespaces are disallowed.
2. `drop`: when started as root, to nobody (setgroups([]), setgid, setuid; 65534 unless /etc/passwd
   says otherwise), checked by trying to get root back. The pipes the worker inherited stay open
   and usable; it never opens anything after this.
3. `user_ns`: a new user namespace with no uid mapping; with the network namespace when step 1 could
   not make one (not root). Skipped when that is disallowed, with the kernel's reason.
4. `seccomp`: a filter (default allow) that makes the dangerous syscalls fail with EPERM, which a
   program sees as PermissionError and the parent reports as a refusal by the OS layer: sockets and
   connects, execve/execveat, new processes (clone without CLONE_THREAD, fork, vfork; clone3 answers
   ENOSYS so that a thread falls back to clone, whose flags the filter can read), ptrace and the
   other process inspectors, mount and namespace changes, io_uring (its operations would bypass the
   filter), and writes outside the already-open pipes: open/openat with a write, create or truncate
   flag, and every path-changing call (unlink, rename, mkdir, link, chmod, truncate, ...).
   write() on an open fd stays allowed. numpy's threads are set to 1 by the parent's environment, so
   nothing numpy needs is denied.
"""

from __future__ import annotations

import ctypes
import errno
import os

CLONE_NEWUSER = 0x10000000
CLONE_NEWNET = 0x40000000
CLONE_THREAD = 0x00010000
LAYERS = ("drop", "net_ns", "user_ns", "seccomp")

_DENY_ALWAYS = (
    "socket", "socketpair", "connect", "bind", "listen", "accept", "accept4",
    "execve", "execveat", "fork", "vfork",
    "ptrace", "process_vm_readv", "process_vm_writev", "pidfd_getfd", "kcmp",
    "mount", "umount2", "pivot_root", "chroot", "unshare", "setns", "move_mount", "open_tree",
    "fsopen", "fsmount", "fsconfig", "fspick", "mount_setattr",
    "io_uring_setup", "io_uring_enter", "io_uring_register",
    "bpf", "perf_event_open", "userfaultfd", "keyctl", "add_key", "request_key",
    "init_module", "finit_module", "delete_module", "kexec_load", "kexec_file_load", "reboot",
    "swapon", "swapoff", "acct", "quotactl", "sethostname", "setdomainname",
    "settimeofday", "clock_settime", "adjtimex", "syslog", "iopl", "ioperm",
    "creat", "openat2", "open_by_handle_at", "name_to_handle_at",
    "unlink", "unlinkat", "rename", "renameat", "renameat2", "mkdir", "mkdirat", "rmdir",
    "link", "linkat", "symlink", "symlinkat", "mknod", "mknodat", "truncate", "ftruncate",
    "chmod", "fchmod", "fchmodat", "chown", "fchown", "lchown", "fchownat",
    "utime", "utimes", "utimensat", "futimesat",
    "setxattr", "lsetxattr", "fsetxattr", "removexattr", "lremovexattr", "fremovexattr",
    "setuid", "setgid", "setreuid", "setregid", "setresuid", "setresgid", "setgroups",
)
# open-family flags that make a write possible: the access mode bits, create and truncate.
_WRITE_FLAG_MASKS = ((os.O_ACCMODE, os.O_WRONLY), (os.O_ACCMODE, os.O_RDWR), (os.O_ACCMODE, os.O_ACCMODE),
                     (os.O_CREAT, os.O_CREAT), (os.O_TRUNC, os.O_TRUNC))


def _libc():
    return ctypes.CDLL(None, use_errno=True)


def _unshare(flags: int) -> str | None:
    """None when done, else the kernel's reason."""
    libc = _libc()
    if libc.unshare(flags) == 0:
        return None
    err = ctypes.get_errno()
    return f"unshare failed: {errno.errorcode.get(err, err)} ({os.strerror(err)})"


def _nobody() -> tuple[int, int]:
    try:
        import pwd  # heavy: only at start-up, before any request

        pw = pwd.getpwnam("nobody")
        return pw.pw_uid, pw.pw_gid
    except (ImportError, KeyError, OSError):
        return 65534, 65534


def _drop() -> tuple[bool, str]:
    if os.geteuid() != 0:
        return False, f"not started as root (uid {os.getuid()}): nothing to drop"
    uid, gid = _nobody()
    try:
        os.setgroups([])
        os.setresgid(gid, gid, gid)
        os.setresuid(uid, uid, uid)
    except OSError as exc:
        return False, f"could not drop to uid {uid}: {exc}"
    try:
        os.setuid(0)
        return False, "dropped, but root came back (setuid(0) succeeded)"
    except OSError:
        pass
    if os.getresuid() != (uid, uid, uid) or os.getresgid() != (gid, gid, gid) or os.getgroups():
        return False, "the drop did not take"
    return True, f"uid {uid} gid {gid}, no supplementary groups (started as root)"


def _import_seccomp():
    """pyseccomp, or why not: imported before the drop (nobody may not read the interpreter's files)."""
    try:
        import pyseccomp  # heavy: only at start-up, ctypes over libseccomp

        return pyseccomp
    except Exception as exc:  # noqa: BLE001 - no binding or no libseccomp: say so
        return f"pyseccomp unavailable ({type(exc).__name__}: {exc})"


def _seccomp(S) -> tuple[bool, str]:
    if isinstance(S, str):
        return False, S
    try:
        f = S.SyscallFilter(S.ALLOW)
        deny = S.ERRNO(errno.EPERM)
        skipped = []

        def rule(action, name, *args):
            try:
                f.add_rule(action, name, *args)
            except Exception:  # noqa: BLE001 - a syscall this architecture does not have
                skipped.append(name)

        for name in _DENY_ALWAYS:
            rule(deny, name)
        rule(S.ERRNO(errno.ENOSYS), "clone3")  # glibc then falls back to clone, filtered below
        rule(deny, "clone", S.Arg(0, S.MASKED_EQ, CLONE_THREAD, 0))  # a new process, not a thread
        for index, name in ((1, "open"), (2, "openat")):
            for mask, value in _WRITE_FLAG_MASKS:
                rule(deny, name, S.Arg(index, S.MASKED_EQ, mask, value))
        f.load()
    except Exception as exc:  # noqa: BLE001
        return False, f"the filter could not be loaded ({type(exc).__name__}: {exc})"
    extra = f"; not on this architecture: {', '.join(skipped)}" if skipped else ""
    return True, "denies sockets, exec, new processes, ptrace, mount and writes outside open fds (EPERM)" + extra


def install(wanted=LAYERS) -> dict[str, dict]:
    """Put the layers in `wanted` in place, in order; returns {layer: {"active": bool, "detail": str}}."""
    report: dict[str, dict] = {}

    def put(name, active, detail):
        report[name] = {"active": bool(active), "detail": detail}

    seccomp = _import_seccomp() if "seccomp" in wanted else None
    net_done = False
    if "net_ns" in wanted and os.geteuid() == 0:
        why = _unshare(CLONE_NEWNET)
        net_done = why is None
        if net_done:
            put("net_ns", True, "a new network namespace with no interfaces up (made as root)")
    if "drop" in wanted:
        put("drop", *_drop())
    else:
        put("drop", False, "switched off (test-only setting)")
    if "user_ns" in wanted or ("net_ns" in wanted and not net_done):
        flags = CLONE_NEWUSER | (CLONE_NEWNET if "net_ns" in wanted and not net_done else 0)
        why = _unshare(flags)
        if "user_ns" in wanted:
            put("user_ns", why is None, "a new user namespace with no uid mapping" if why is None
                else f"not allowed here: {why}")
        if flags & CLONE_NEWNET:
            net_done = why is None
            put("net_ns", net_done, "a new network namespace with no interfaces up (with the user namespace)"
                if net_done else f"not allowed here (not root, and no user namespace): {why}")
    if "user_ns" not in wanted:
        put("user_ns", False, "switched off (test-only setting)")
    if "net_ns" not in wanted:
        put("net_ns", False, "switched off (test-only setting)")
    if "seccomp" in wanted:
        put("seccomp", *_seccomp(seccomp))
    else:
        put("seccomp", False, "switched off (test-only setting)")
    return {k: report[k] for k in LAYERS}
