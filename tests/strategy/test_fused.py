"""The fused inference module computes what the student it was built from computes."""

from __future__ import annotations

import random

import pytest
import torch

from services.strategy import student as st
from services.strategy.fused import fuse
from services.strategy.synthetic import synthetic_image
from shared.messages import EgoState, ObjectList
from tests.trigger.helpers import obj

CFG = st.StudentConfig(image_width=48, image_height=32, channels=(8, 16, 16), hidden=16)


def _inputs(config: st.StudentConfig, n: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
    rng = random.Random(3)
    xs, es = [], []
    for i in range(n):
        ego = EgoState(sim_time_s=0, tick=0, x_m=0, y_m=0, yaw_rad=0, speed_mps=0.5 * i)
        objs = ObjectList(
            sim_time_s=0,
            tick=0,
            objects=[
                obj(j, 0.9, x_m=6.0 + 5 * j + i).model_copy(update={"y_m": 1.5 * (j - 1)})
                for j in range(i % 4)  # 0 to 3 objects: empty and partly filled slots
            ],
        )
        x, e = st.preprocess(synthetic_image(i % 5, rng), ego, config, objects=objs)
        xs.append(x)
        es.append(e)
    return torch.stack(xs), torch.stack(es)


def _with_statistics(net: st.StudentNet, seed: int) -> st.StudentNet:
    """Batch norms with non-trivial running statistics and affine terms, so folding them
    into the convs is actually exercised (fresh ones are the identity)."""
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.2)
    return net.eval()


@pytest.mark.parametrize("members", [1, 3])
@pytest.mark.parametrize("encoder", ["set", "flat"])
def test_fused_matches_the_unfused_student(members, encoder):
    torch.manual_seed(members)
    config = CFG.model_copy(update={"object_encoder": encoder})
    nets = [_with_statistics(st.StudentNet(config), k) for k in range(members)]
    model = nets[0] if members == 1 else st.StudentEnsemble(nets).eval()
    x, e = _inputs(config)
    want = model.predict_proba(x, e)
    got = fuse(model).predict_proba(x, e)
    assert got.shape == want.shape
    assert torch.allclose(got, want, atol=1e-5)
    # one sample at a time (serving) gives the batch's rows
    assert torch.allclose(fuse(model).predict_proba(x[2:3], e[2:3]), want[2:3], atol=1e-5)


def test_fused_is_built_once_per_loaded_checkpoint_and_leaves_the_model_alone(tmp_path):
    torch.manual_seed(0)
    ens = st.StudentEnsemble([_with_statistics(st.StudentNet(CFG), k) for k in range(2)])
    loaded = st.load_checkpoint(st.save_checkpoint(tmp_path / "s.pt", ens.eval(), {}))
    before = {k: v.clone() for k, v in loaded.model.state_dict().items()}
    assert loaded.inference is loaded.inference
    x, e = _inputs(CFG, 2)
    assert torch.allclose(
        loaded.inference.predict_proba(x, e), loaded.model.predict_proba(x, e), atol=1e-5
    )
    after = loaded.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_the_shipped_student_gives_the_same_answers_fused():
    from services.strategy.config import DEFAULT_CHECKPOINT

    loaded = st.load_checkpoint(DEFAULT_CHECKPOINT)
    x, e = _inputs(loaded.config, 8)
    want = loaded.model.predict_proba(x, e)
    got = loaded.inference.predict_proba(x, e)
    assert torch.allclose(got, want, atol=1e-5)
    assert torch.equal(got.argmax(1), want.argmax(1))
