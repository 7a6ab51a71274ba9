"""Topic patterns for the recorder, the replayer and the viewer: relative zenoh key expressions
(``scan``, ``health/*``, ``mcu/**``) checked against the topics amrd publishes."""

from __future__ import annotations

import zenoh

from ..bus import _strip_zenoh_location

# The topics of docs/architecture.md (a pattern matching none of them is most likely a typo).
KNOWN_TOPICS = (
    "scan", "odom", "slam/pose", "slam/map", "map", "amcl/pose", "amcl/particles", "tf/map_odom", "pose",
    "path", "nav/status", "nav/feedback", "tracker/target", "cmd/wheels", "cmd/keyboard", "cmd/stop",
    "cmd/vel/nav", "cmd/vel/teleop", "cmd/vel/arbitrated", "cmd/vel/safe", "arbiter/state",
    "collision_monitor/state", "controller/status", "costmap/obstacles", "mcu/feedback", "health/daemon",
    "health/lidar", "clock", "sim/truth",
)


class TopicPatternError(ValueError):
    """A topic pattern that is not a relative key expression, or that matches no amrd topic."""


def check_patterns(patterns: list[str], *, allow_unknown: bool = False) -> list[str]:
    """The patterns, each checked: a valid relative key expression and (unless ``allow_unknown``)
    matching at least one topic of ``KNOWN_TOPICS``."""
    if not patterns:
        raise TopicPatternError("no topic pattern given")
    out = []
    for pat in patterns:
        if not isinstance(pat, str) or not pat or pat.startswith("/") or pat.endswith("/") or "//" in pat:
            raise TopicPatternError(f"bad topic pattern {pat!r}: a relative key such as 'scan', 'health/*' or 'mcu/**'")
        try:
            ke = zenoh.KeyExpr(f"amr/x/{pat}")
        except zenoh.ZError as exc:
            raise TopicPatternError(f"bad topic pattern {pat!r}: not a zenoh key expression ({_strip_zenoh_location(str(exc))})") from None
        if not allow_unknown and not any(ke.intersects(zenoh.KeyExpr(f"amr/x/{t}")) for t in KNOWN_TOPICS):
            raise TopicPatternError(f"topic pattern {pat!r} matches no amrd topic (known: {', '.join(KNOWN_TOPICS)}; "
                                    "'*' is one level, '**' any depth)")
        out.append(pat)
    return out


def matches(pattern: str, topic: str) -> bool:
    return zenoh.KeyExpr(f"amr/x/{pattern}").intersects(zenoh.KeyExpr(f"amr/x/{topic}"))
