"""The recovery patience (agentd.runtime.patience): pure, driven with made-up times."""

from agentd.runtime.patience import Patience


def test_each_needless_fetch_doubles_the_patience_up_to_the_cap():
    p = Patience(0.05, 1.0, 5.0)
    assert p.update(0, 0.0) == 0.05
    assert p.update(1, 0.1) == 0.1
    assert p.update(3, 0.2) == 0.4          # two more in one tick: doubled twice
    assert p.update(4, 0.3) == 0.8
    assert p.update(10**6, 0.4) == 1.0      # many at once: the cap, no overflow


def test_without_needless_fetches_it_decays_to_the_base_with_its_half_life():
    p = Patience(0.05, 1.0, 5.0)
    p.update(0, 0.0)
    for k in range(5):
        p.update(k + 1, 0.0)
    assert p.seconds == 1.0
    assert abs(p.update(5, 5.0) - 0.5) < 1e-12    # 5 s later: half
    assert abs(p.update(5, 10.0) - 0.25) < 1e-12
    assert p.update(5, 100.0) == 0.05              # never below the base
    assert p.update(5, 200.0) == 0.05
