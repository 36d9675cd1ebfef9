"""A person labelling queries in a browser: a local web app over the run's label store.

One process. The loop runs as always and asks `WebUser.label` for a query's labels (or
`WebUser.compare` for a comparison's answer); that call hands the query to a
:class:`LabelDesk` and waits. A small Starlette app, served by
uvicorn on a thread of the same process, shows the desk's current query to the browser
and takes its answer. An answer is acknowledged only after the loop has committed it to
`labels.sqlite` (the loop calls `WebUser.stored`), so a label the page calls saved is on
disk, and a killed run resumes with `rqst run --resume RUN_DIR --user web` asking only for
the rest.

Why Starlette: the app is a handful of routes over an in-process object, with no schemas
to publish, and Starlette is the small, well-kept ASGI toolkit under FastAPI itself; it
and uvicorn are all the app needs. The page is plain HTML/CSS/JS served from the package:
no build step, no CDN.

Safety: the server binds 127.0.0.1 unless told otherwise (with a warning); every request
must carry the run's random token (`?token=` or the `X-Rqst-Token` header) and a `Host`
header naming this machine or the address it listens on, with its port (against DNS
rebinding), or gets 403; a body must be JSON sent as `application/json` (415 otherwise,
400 if malformed) of at most 64 KiB (413); nothing is written but through the loop's label
store.
"""

from rqst.users.web.app import ModelView, View, create_app
from rqst.users.web.desk import (
    ACK_TIMEOUT_S,
    HISTORY,
    LOCAL_HOSTS,
    MAX_BODY,
    WILDCARDS,
    DeskClosed,
    LabelDesk,
)
from rqst.users.web.server import WebServer
from rqst.users.web.user import WebUser

__all__ = [
    "ACK_TIMEOUT_S",
    "HISTORY",
    "LOCAL_HOSTS",
    "MAX_BODY",
    "WILDCARDS",
    "DeskClosed",
    "LabelDesk",
    "ModelView",
    "View",
    "WebServer",
    "WebUser",
    "create_app",
]
