"""The app served by uvicorn on a thread of this process."""

from __future__ import annotations

import socket
import threading
from typing import Any

from rqst.errors import RqstError


class ServerError(RqstError, RuntimeError):
    """The labelling app cannot listen where it was asked to, or did not start."""


class WebServer:
    """uvicorn serving an app on a thread of this process."""

    def __init__(self, app: Any, host: str = "127.0.0.1", port: int = 0) -> None:
        import uvicorn

        try:
            self.sock = socket.create_server((host, port))
        except OSError as err:
            raise ServerError(
                f"the labelling app cannot listen on {host}:{port} ({err.strerror or err}); "
                "choose another --port (0: a free one) or --host"
            ) from None
        self.host, self.port = host, self.sock.getsockname()[1]
        config = uvicorn.Config(app, log_level="warning", lifespan="off", access_log=False)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True
        )

    def start(self) -> None:
        self.thread.start()
        while not self.server.started and self.thread.is_alive():
            threading.Event().wait(0.01)
        if not self.server.started:
            self.sock.close()
            raise ServerError(f"the labelling app on {self.host}:{self.port} failed to start")

    def stop(self) -> None:
        self.server.should_exit = True
        if self.thread.is_alive():
            self.thread.join(timeout=5)
        self.sock.close()
