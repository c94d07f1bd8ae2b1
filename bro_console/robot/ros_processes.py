"""Start and stop a ROS 1 master and the dVRK emulator as child processes (tests, demos, local runs).

Everything listens on loopback (``ROS_IP=127.0.0.1``). rospy allows one node per process and binds it
to the master it first sees, so a process that hosts a driver should take its master from
:func:`shared_rosmaster` (one per process, stopped at exit) rather than start its own.
"""

from __future__ import annotations

import atexit
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import xmlrpc.client
from dataclasses import dataclass


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def ros_environment(master_uri: str) -> dict[str, str]:
    """A copy of ``os.environ`` pointing ROS at ``master_uri`` on loopback."""
    env = dict(os.environ)
    env.update(ROS_MASTER_URI=master_uri, ROS_IP="127.0.0.1")
    env.pop("ROS_HOSTNAME", None)
    return env


def _stop_process(process: subprocess.Popen, timeout_s: float = 5.0) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout_s)


@dataclass
class RosMaster:
    """A running ``rosmaster --core`` child process."""

    uri: str
    process: subprocess.Popen

    def stop(self) -> None:
        """Terminate the master (idempotent)."""
        _stop_process(self.process)


def start_rosmaster(port: int | None = None, *, timeout_s: float = 10.0) -> RosMaster:
    """Start ``rosmaster --core`` on 127.0.0.1 (a free port by default) and wait until it answers."""
    port = free_port() if port is None else port
    uri = f"http://127.0.0.1:{port}/"
    process = subprocess.Popen(["rosmaster", "--core", "-p", str(port), "-w", "2"], env=ros_environment(uri),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            xmlrpc.client.ServerProxy(uri).getPid("/bro_console_probe")
            return RosMaster(uri, process)
        except OSError:
            if process.poll() is not None or time.monotonic() > deadline:
                _stop_process(process)
                raise RuntimeError(f"rosmaster did not start on port {port}") from None
            time.sleep(0.05)


_shared: RosMaster | None = None
_shared_lock = threading.Lock()


def shared_rosmaster() -> RosMaster:
    """This process's master: started on first use, exported in ``os.environ``, stopped at exit."""
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = start_rosmaster()
            os.environ.update(ros_environment(_shared.uri))
            atexit.register(_shared.stop)
        return _shared


class EmulatorProcess:
    """``bro-console dvrk-emulator`` as a child process that can be started, killed and restarted.

    Args:
        master_uri: the ROS master to register with.
        arm: arm namespace.
        extra_args: more command-line options (e.g. ``["--max-speed", "0.1"]``).
    """

    def __init__(self, master_uri: str, arm: str = "PSM1", extra_args: tuple[str, ...] = ()) -> None:
        self.master_uri = master_uri
        self.arm = arm
        self.extra_args = extra_args
        self.process: subprocess.Popen | None = None

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the emulator and wait until it reports its topics registered."""
        if self.process is not None and self.process.poll() is None:
            raise RuntimeError("the emulator is already running")
        command = [sys.executable, "-m", "bro_console.cli", "dvrk-emulator", "--arm", self.arm, *self.extra_args]
        env = ros_environment(self.master_uri)
        env.setdefault("OMP_NUM_THREADS", "1")
        self.process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True, start_new_session=True)
        ready = threading.Event()
        lines: list[str] = []

        def read() -> None:
            assert self.process is not None and self.process.stdout is not None
            for line in self.process.stdout:  # keep draining so the child never blocks on a full pipe
                lines.append(line)
                if "ready" in line:
                    ready.set()

        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + timeout_s
        while not ready.wait(0.05):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("dvrk-emulator did not become ready:\n" + "".join(lines[-20:]))

    def kill(self) -> None:
        """SIGKILL, as a crash or a pulled cable would (no unregistering)."""
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait(5.0)

    def stop(self) -> None:
        """Terminate cleanly (idempotent)."""
        if self.process is not None:
            _stop_process(self.process)
