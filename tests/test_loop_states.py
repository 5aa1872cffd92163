"""The run state machine."""

import pytest

from hil.loop.states import TRANSITIONS, IllegalTransition, RunState, RunStateMachine

S = RunState


def test_the_normal_path_and_history():
    seen = []
    sm = RunStateMachine(on_change=seen.append)
    for k, target in enumerate([S.CONFIGURING, S.ARMED, S.RUNNING, S.HELD, S.RUNNING,
                                S.STOPPING, S.DONE]):
        sm.move(target, tick=k, reason=f"step {k}")
    assert sm.state is S.DONE
    assert seen[-1] is S.DONE and len(seen) == 7
    assert [(h.tick, h.source, h.target) for h in sm.history[2:4]] == [
        (2, S.ARMED, S.RUNNING), (3, S.RUNNING, S.HELD)]
    sm.reset()
    assert sm.state is S.IDLE


@pytest.mark.parametrize("state", [s for s in RunState if s is not S.FAULTED])
def test_faulted_from_any_state(state):
    sm = RunStateMachine()
    sm.state = state
    sm.fault("drive alarm", tick=12)
    assert sm.state is S.FAULTED
    assert (sm.fault_reason, sm.fault_tick) == ("drive alarm", 12)
    sm.fault("a second reason", tick=13)  # the first reason is kept
    assert sm.fault_reason == "drive alarm"
    sm.reset()
    assert sm.state is S.IDLE and sm.fault_reason == ""


@pytest.mark.parametrize("state,target", [
    (S.IDLE, S.RUNNING), (S.CONFIGURING, S.RUNNING), (S.ARMED, S.HELD), (S.RUNNING, S.ARMED),
    (S.HELD, S.DONE), (S.STOPPING, S.RUNNING), (S.DONE, S.RUNNING), (S.FAULTED, S.RUNNING)])
def test_illegal_moves_name_the_current_state(state, target):
    sm = RunStateMachine()
    sm.state = state
    with pytest.raises(IllegalTransition, match=f"from {state.label}") as err:
        sm.move(target)
    assert err.value.current is state and err.value.wanted is target
    assert sm.state is state and sm.history == []


@pytest.mark.parametrize("state", [S.IDLE, S.CONFIGURING, S.ARMED, S.RUNNING, S.HELD,
                                   S.STOPPING])
def test_reset_only_from_done_or_faulted(state):
    sm = RunStateMachine()
    sm.state = state
    with pytest.raises(IllegalTransition, match=f"from {state.label}"):
        sm.reset()


def test_table_is_the_issue_s():
    assert TRANSITIONS[S.RUNNING] == {S.HELD, S.STOPPING, S.FAULTED}
    assert TRANSITIONS[S.HELD] == {S.RUNNING, S.STOPPING, S.FAULTED}
    assert TRANSITIONS[S.DONE] == {S.IDLE, S.FAULTED}
    assert TRANSITIONS[S.FAULTED] == {S.IDLE}
