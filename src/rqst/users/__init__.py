"""Who answers a run's queries: the table of user kinds (`--user`), and the people who
label by hand (at a terminal, `users.terminal`; in a browser, `users.web`)."""

from rqst.users.registry import (
    ENTRY_POINT_GROUP,
    UserKind,
    UserKindError,
    check_user_kind,
    get_user_kind,
    register_user_kind,
    unregister_user_kind,
    user_kind_names,
)

__all__ = [
    "ENTRY_POINT_GROUP",
    "UserKind",
    "UserKindError",
    "check_user_kind",
    "get_user_kind",
    "register_user_kind",
    "unregister_user_kind",
    "user_kind_names",
]
