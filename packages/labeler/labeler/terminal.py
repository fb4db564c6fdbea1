"""The controlling terminal as a key source: cbreak, non-blocking, always restored (ROS-free)."""

from __future__ import annotations

import atexit
import os
import select
import shutil
import termios
import tty


class NoTerminal(RuntimeError):
    """The process has no controlling terminal to read keys from."""


class Terminal:
    """``/dev/tty`` in cbreak mode: keys arrive one by one without echo, Ctrl-C still sends
    SIGINT. ``restore()`` (also run at exit) puts the saved mode back; call it from every way
    out (the node does so in ``destroy_node``, which runs after Ctrl-C, SIGTERM and errors)."""

    def __init__(self, path: str = "/dev/tty") -> None:
        try:
            self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        except OSError as exc:
            raise NoTerminal(
                f"no controlling terminal ({path}: {exc.strerror}): the keyboard labeller reads "
                "keys from a terminal - run `./dlgpd label` in a terminal of its own (not under "
                "`dlgpd up`, whose nodes have none), or use source:=scripted"
            ) from None
        if not os.isatty(self.fd):
            os.close(self.fd)
            raise NoTerminal(f"{path} is not a terminal")
        self.saved = termios.tcgetattr(self.fd)
        self._restored = False
        self._shown = ""
        tty.setcbreak(self.fd)
        atexit.register(self.restore)

    def read_keys(self) -> str:
        """Whatever keys were typed since the last call ('' when none); never blocks."""
        if self._restored:
            return ""
        keys = []
        while select.select([self.fd], [], [], 0)[0]:
            data = os.read(self.fd, 64)
            if not data:
                break
            keys.append(data.decode(errors="ignore"))
        return "".join(keys)

    def status(self, text: str) -> None:
        """Redraw the one-line status in place (when it changed)."""
        if self._restored or text == self._shown:
            return
        self._shown = text
        width = shutil.get_terminal_size((100, 20)).columns
        os.write(self.fd, ("\r\x1b[K" + text[: max(10, width - 1)]).encode())

    def restore(self) -> None:
        if self._restored:
            return
        self._restored = True
        try:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self.saved)
            os.write(self.fd, b"\r\n")
        except OSError:
            pass
        finally:
            os.close(self.fd)
