"""Hector-style scan matching (seed §2.2.1, §4.1, §4.2): log-odds multi-resolution grids, the
Gauss-Newton matcher with failure detection and correlative recovery, log readers and the
offline front end. Pure numerics and file readers: no bus, no asyncio."""

from .grid import LogOddsGrid, MultiResolutionMap
from .matcher import DEGENERATE, LOST, RECOVERED, TRACKING, MatchResult, ScanMatcher

__all__ = ["LogOddsGrid", "MultiResolutionMap", "MatchResult", "ScanMatcher",
           "TRACKING", "RECOVERED", "DEGENERATE", "LOST"]
