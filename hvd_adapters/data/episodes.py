"""Episode lists as a user writes them on the command line (`--expert-episodes 0,3,7`,
`--truncated-episodes 4,9`): the episodes' `episode_index` values, comma-separated."""

from __future__ import annotations

import re

from hvd_adapters.errors import ConfigError


def parse_expert_episodes(text: str | None, flag: str = "--expert-episodes",
                          which: str = "expert") -> list[int] | None:
    """--expert-episodes 0,3,7 -> [0, 3, 7] (or another episode-list `flag`, naming `which`
    episodes); anything else is refused, naming the items."""
    if not text:
        return None
    items = [x.strip() for x in str(text).split(",")]
    bad = [x for x in items if not re.fullmatch(r"\d+", x)]
    if bad:
        raise ConfigError(f"{flag} {text!r}: {bad} are not episode indices; write the {which} "
                          "episodes' episode_index values separated by commas, "
                          f"e.g. {flag} 0,1,5")
    return [int(x) for x in items]
