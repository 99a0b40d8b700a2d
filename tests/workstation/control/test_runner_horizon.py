"""The execution horizon: with ``steps_per_inference = 0`` (what ``egoguide eval`` uses) each chunk is
executed for half its duration — 4 ticks of a 16-step, 20 Hz chunk at 10 Hz — its remaining targets
re-sent in between, then the policy is asked again."""

from __future__ import annotations

import numpy as np
from deploy_support import Rig
from test_bridge_timing import ConstantVelocity

from egoguide.workstation.control.runner import execution_horizon


def test_half_the_chunk():
    assert execution_horizon(ConstantVelocity((0, 0, 0), chunk=16), 10.0) == 4
    assert execution_horizon(ConstantVelocity((0, 0, 0), chunk=8), 10.0) == 2
    assert execution_horizon(ConstantVelocity((0, 0, 0), chunk=16), 20.0) == 8
    assert execution_horizon(object(), 10.0) == 1  # a policy that does not say: every tick


def test_the_runner_executes_each_chunk_for_the_horizon():
    with Rig(ConstantVelocity((0.05, 0, 0), chunk=16), steps_per_inference=0) as rig:
        r = rig.runner
        p0 = rig.tool_position()
        r.run(max_ticks=12)
        ticks = list(r.ticks)
        assert r.steps_per_inference == 4
        assert [t.inferred for t in ticks] == [True, False, False, False] * 3
        assert r.counters.commands == 12 and not r.counters.refused  # the chunk's rest re-sent each tick
        assert rig.bridge.counters.accepted == 11  # the last command is taken in at the bridge's next cycle
        assert rig.tool_position()[0] > p0[0] + 0.04
        # the re-sent commands are the same chunk, not a new plan: the targets sent on ticks 1-3 are the
        # tail of what tick 0 sent
        sent = {t.k: t for t in ticks}
        assert all(sent[k].n_targets < sent[0].n_targets for k in (1, 2, 3))
        assert np.all([sent[k].seq > 0 for k in range(12)])
