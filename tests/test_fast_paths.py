"""The parallel helpers give the same values as the straightforward loops they replace."""
import pytest


def test_background_returns_and_raises():
    from stemmap.parallel import Background

    assert Background(sum, [1, 2, 3]).result() == 6
    job = Background(int, "not a number")
    with pytest.raises(ValueError):
        job.result()


def _item(state, i):
    if state == "fail" and i == 37:
        raise KeyError("item 37")
    return i * i


def test_map_items_in_order_with_progress_and_errors():
    from stemmap.parallel import map_items

    seen = []
    assert map_items(_item, 100, None, workers=2, progress=seen.append) == [i * i for i in range(100)]
    assert sum(seen) == 100
    with pytest.raises(KeyError):  # an item's error (in a worker) is raised here
        map_items(_item, 100, "fail", workers=2)
