"""Who is there: agents' liveliness tokens, one per declaring session, and the supervisor's
notices of tokens that outlived their process.

An agent's token is ``alive/agent/<i>/<session>``: the session of the process that runs it
declares it. zenoh shows one key declared by two sessions as one token (its withdrawal is seen
only when the last one goes), so a second session holding an identity's token under the same
key would hide the first one's death; under its own session id it shows as a second token.
An agent is there while it has a token no notice declared stale. The supervisor, which
spawned the process and saw it end, sends a notice (the ``gone`` command, authenticated) for
the tokens it left behind; every process applies it like the tokens' withdrawal.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class TokenBook:
    """Tokens by agent (1-based): which keys are up, which are declared stale."""

    keys: dict[int, set[str]] = field(default_factory=dict)
    stale: set[str] = field(default_factory=set)

    def alive(self, a: int) -> bool:
        return bool(self.keys.get(a, set()) - self.stale)

    def live_keys(self, a: int) -> set[str]:
        return self.keys.get(a, set()) - self.stale

    def on_token(self, a: int, key: str, up: bool) -> bool | None:
        """A token of agent a appeared (``up``) or vanished; agent a's new state when it
        changed (True: there, False: gone), else None."""
        before = self.alive(a)
        ks = self.keys.setdefault(a, set())
        if up:
            ks.add(key)
        else:
            ks.discard(key)
            self.stale.discard(key)  # gone for good: a later token of that key is a new one
        after = self.alive(a)
        return after if after != before else None

    def declare_stale(self, a: int, keys: list[str]) -> bool | None:
        """The supervisor says these tokens of agent a outlived its process; its new state
        when that changed it."""
        before = self.alive(a)
        self.stale.update(k for k in keys if k in self.keys.get(a, set()))
        after = self.alive(a)
        return after if after != before else None
