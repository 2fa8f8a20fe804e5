"""An RL run that starts from a map saved by an earlier run (``RatSLAMTransform(initial_map=...)``,
``transform.initial_map`` in the training config): the loaded streams continue exactly as the run that saved
them, a one-stream map serves every stream, and bad files fail before any work."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from torchrl_ratslam.envs import BatchedMazeEnv
from torchrl_ratslam.ratslam import RatSLAM
from torchrl_ratslam.transforms import RatSLAMTransform, premap


def _env(batch=1, **kw):
    return TransformedEnv(
        BatchedMazeEnv(batch_size=batch, layout="blodgett", noise={}, seed=0), RatSLAMTransform("maze", **kw)
    )


def _walk(env, acts):
    td = env.reset()
    nodes = [td["node"].clone()]
    for a in acts:
        td = env.step(td.set("action", a.expand(env.batch_size)))["next"]
        nodes.append(td["node"].clone())
    return torch.stack(nodes), env.transform.num_nodes.clone()


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """A pre-mapped Blodgett maze (one stream) and its saved map."""
    env = _env()
    premap(env, progress=False)
    path = env.transform.save(tmp_path_factory.mktemp("maps") / "blodgett.safetensors")
    return env, path


def test_a_run_from_a_saved_map_continues_like_the_run_that_saved_it(mapped):
    env, path = mapped
    acts = torch.randint(0, 4, (80,), generator=torch.Generator().manual_seed(3))
    n_saved = int(env.transform.num_nodes.reshape(-1)[0])
    assert n_saved == 20  # one node per free cell of the Blodgett maze
    ref_nodes, ref_count = _walk(env, acts)
    loaded = _env(initial_map=path)
    nodes, count = _walk(loaded, acts)
    assert torch.equal(nodes, ref_nodes) and torch.equal(count, ref_count)
    assert int(count.reshape(-1)[0]) == n_saved  # the walk found no new place: every state was known


def test_a_one_stream_map_serves_every_stream(mapped):
    _, path = mapped
    acts = torch.randint(0, 4, (40,), generator=torch.Generator().manual_seed(5))
    three = _env(batch=3, initial_map=path)
    td = three.reset()
    assert three.transform.num_nodes.tolist() == [20, 20, 20]  # known before the first step
    assert bool((td["node"] >= 0).all())  # each stream localised on the loaded map at once
    nodes, _ = _walk(three, acts)
    one, _ = _walk(_env(initial_map=path), acts)
    for b in range(3):
        assert torch.equal(nodes[:, b], one[:, 0])


def test_bad_initial_maps_are_refused_before_any_work(mapped, tmp_path):
    _, path = mapped
    with pytest.raises(ValueError, match="initial_map=.*does not exist"):
        RatSLAMTransform("maze", initial_map=tmp_path / "none.safetensors")
    bare = RatSLAM("maze")
    bare.step(torch.zeros(64, 256, dtype=torch.uint8), vtrans=0.0, vrot=0.0, dt=1.0)
    bare_path = bare.save(tmp_path / "bare.safetensors")
    with pytest.raises(ValueError, match="holds no topology graph"):
        RatSLAMTransform("maze", initial_map=bare_path)
    with pytest.raises(ValueError, match=r"another RatSLAM config \(differs in \['vt_match_threshold'\]\)"):
        from torchrl_ratslam.ratslam import RatSLAMConfig

        RatSLAMTransform(RatSLAMConfig.from_preset("maze").replace(vt_match_threshold=0.5), initial_map=path)
    t = RatSLAMTransform("auto", initial_map=path)  # 'auto' takes the map's config
    assert t.config == RatSLAM.load(path).config
    (tmp_path / "junk.safetensors").write_bytes(b"not a map")
    with pytest.raises(ValueError, match="initial_map="):
        RatSLAMTransform("maze", initial_map=tmp_path / "junk.safetensors")


def test_a_map_of_another_stream_count_is_refused_at_reset(tmp_path):
    two = _env(batch=2)
    two.rollout(3, break_when_any_done=False)
    path = two.transform.save(tmp_path / "two.safetensors")
    three = _env(batch=3, initial_map=path)
    with pytest.raises(ValueError, match="has 2 streams; expected 1"):
        three.reset()
    assert three.transform.slam is None  # nothing was built: the transform is as never reset
