"""The learning loop (Algorithm 1) and what it plugs together: `config` (method and loop
settings), `user` (who labels), `sources` (where queries come from), `ahead` (work sent
ahead while a person answers) and `run` (the loop itself, as a state and its steps)."""

from rqst.domain import LearnerState, QuerySource
from rqst.loop.ahead import settle, take
from rqst.loop.config import LoopConfig, MethodConfig, method_choices
from rqst.loop.run import Evaluation, RunResult, run_loop
from rqst.loop.sources import SynthesisSource, make_source
from rqst.loop.user import SimulatedUser, Undo, User, answerer

__all__ = [
    "Evaluation",
    "LearnerState",
    "LoopConfig",
    "MethodConfig",
    "QuerySource",
    "RunResult",
    "SimulatedUser",
    "SynthesisSource",
    "Undo",
    "User",
    "answerer",
    "make_source",
    "method_choices",
    "run_loop",
    "settle",
    "take",
]
