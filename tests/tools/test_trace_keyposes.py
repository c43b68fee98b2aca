"""tools/trace_keyposes.py: the head's decision it prints is the frame and template its
distribution makes most likely."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from topic_rl.modules.keypose_head import frame_layout
from topic_rl.modules.policy import make_policy
from topic_rl.modules.text import FrozenTextEncoder

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import trace_keyposes  # noqa: E402


def test_the_printed_decision_names_the_frame_the_head_is_pointed_at(tiny_suite):
    q = torch.tensor([0.0, 1.0, 0.0, 0.0])
    obs = TensorDict({"agent": {"qpos": torch.zeros(9)},
                      "extra": {"tcp_pose": torch.cat([torch.tensor([0.0, 0.0, 0.3]), q]),
                                "obj_pose": torch.tensor([0.05, 0.02, 0.02, 1.0, 0, 0, 0]),
                                "goal_pos": torch.tensor([0.1, -0.1, 0.2])}}, [])
    torch.manual_seed(0)
    policy = make_policy(tiny_suite.instructions, FrozenTextEncoder(),
                         [("agent", "qpos"), ("extra", "tcp_pose"), ("extra", "obj_pose"), ("extra", "goal_pos")],
                         action_dim=7, horizon=1, width=32, depth=1, action="keypose")
    head = policy.module[-1].module
    td = TensorDict({"observation": obs, "instruction": torch.tensor(0)}, [])
    with torch.no_grad():
        names = TensorDictSequential(*list(policy.module)[:-1])(td.clone(False).unsqueeze(0))["obs_tokens", "names"]
        layout = frame_layout(obs.unsqueeze(0), head.max_entry_dim)
        goal = names[0, layout.token_index[layout.keys.index(("extra", "goal_pos"))]]
        head.frame_query.weight.zero_()
        head.frame_query.bias.zero_()
        head.template_frame[3] = 50 * head.frame_key(goal)  # template 3's own frame: the goal
        head.proto_logits.weight.zero_()
        head.proto_logits.bias.zero_()
        head.proto_logits.bias[3] = 50.0
    text = trace_keyposes._decision(policy, td)
    assert text.startswith("frame goal_pos (1.00 given the template), template 3 (1.00)"), text
