import torch
from torch import nn

from topic_rl.objectives.ewc import EWCLoss


def test_ewc_penalty_zero_at_anchor_and_grows_with_distance():
    torch.manual_seed(0)
    net = nn.Linear(4, 2)
    ewc = EWCLoss(dict(net.named_parameters()), weight=2.0)
    batches = [torch.randn(16, 4) for _ in range(3)]
    ewc.consolidate(lambda x: net(x).pow(2).mean(), batches)
    assert ewc()["loss_ewc"].item() == 0.0
    values = []
    for step in (0.01, 0.1, 1.0):
        with torch.no_grad():
            for k, p in net.named_parameters():
                p.copy_(ewc.anchor[k] + step)
        values.append(ewc()["loss_ewc"].item())
    assert 0 < values[0] < values[1] < values[2]
    # importance normalised to mean 1 over all parameters; penalty = w/2 * sum F * d^2
    fisher = torch.cat([f.flatten() for f in ewc.fisher.values()])
    assert abs(fisher.mean().item() - 1) < 1e-5
    assert abs(values[2] - 0.5 * 2.0 * fisher.sum().item()) < 1e-3
    # accumulated over sessions and restored from its state
    ewc.consolidate(lambda x: net(x).pow(2).mean(), batches)
    assert ewc.sessions == 2
    other = EWCLoss(dict(net.named_parameters()), weight=2.0)
    other.load_state_dict(ewc.state_dict())
    assert other()["loss_ewc"].item() == ewc()["loss_ewc"].item()
