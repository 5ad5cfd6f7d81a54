"""The sessions' states and the one table of their transitions."""

from __future__ import annotations

import ast
import inspect
from collections import deque

import pytest

from sgi.errors import SGIError
from sgi.transport.session import client, server
from sgi.transport.session.state import (
    CLIENT_TRANSITIONS,
    SERVER_TRANSITIONS,
    ClientState,
    IllegalTransition,
    ServerState,
    transition,
)

TABLES = [
    (SERVER_TRANSITIONS, ServerState, ServerState.SENDING, ServerState.CLOSED),
    (CLIENT_TRANSITIONS, ClientState, ClientState.REQUESTING, ClientState.CLOSED),
]


def _reachable(table, start) -> set:
    seen, queue = {start}, deque([start])
    while queue:
        for nxt in table[queue.popleft()]:
            if nxt not in seen:
                seen.add(nxt)
                queue.append(nxt)
    return seen


@pytest.mark.parametrize("table, states, initial, final", TABLES)
def test_every_state_is_reachable_and_every_state_can_close(table, states, initial, final):
    assert set(table) == set(states)  # one row per state
    assert _reachable(table, initial) == set(states)
    for state in states:
        assert final in _reachable(table, state)  # no state the session cannot leave
    assert table[final] == frozenset()  # closed is for good


@pytest.mark.parametrize("table, states, initial, final", TABLES)
def test_every_move_outside_the_table_raises(table, states, initial, final):
    for current in states:
        for new in states:
            if new in table[current]:
                assert transition(table, current, new) is new
            else:
                with pytest.raises(IllegalTransition, match=f"{current.name} -> {new.name}"):
                    transition(table, current, new)


def test_an_illegal_transition_is_a_bug_not_a_peer_error():
    # The receive paths drop datagrams that raise SGIError; a bug must not hide there.
    assert not issubclass(IllegalTransition, SGIError)


@pytest.mark.parametrize(
    "module, cls, table, initial",
    [
        (server, "ServerSession", "SERVER_TRANSITIONS", "ServerState.SENDING"),
        (client, "ClientSession", "CLIENT_TRANSITIONS", "ClientState.REQUESTING"),
    ],
)
def test_the_sessions_change_state_only_through_their_table(module, cls, table, initial):
    """Every ``self.state = ...``: the initial state, or ``transition(TABLE, self.state, X)``."""
    tree = ast.parse(inspect.getsource(getattr(module, cls)))
    assignments = [
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.Assign)
        and any(ast.unparse(t) == "self.state" for t in node.targets)
    ]
    assert assignments
    for node in assignments:
        value = ast.unparse(node.value)
        assert value == initial or value.startswith(f"transition({table}, self.state, "), value
    assert sum(ast.unparse(n.value) == initial for n in assignments) == 1
