import numpy as np
import pytest

from fapc.data import labels


def test_benchmark_ids_map_to_their_index_and_others_are_ignored():
    ids = np.arange(41)
    classes = labels.nyu40_to_class(ids)
    for index, nyu in enumerate(labels.SCANNET20_NYU40_IDS):
        assert classes[nyu] == index
    others = [i for i in range(41) if i not in labels.SCANNET20_NYU40_IDS]
    assert np.all(classes[others] == labels.IGNORE)
    assert len(labels.CLASS_NAMES) == labels.NUM_CLASSES == len(labels.PALETTE)


def test_round_trip_and_colours():
    classes = np.arange(20, dtype=np.uint8)
    assert np.array_equal(labels.nyu40_to_class(labels.class_to_nyu40(classes)), classes)
    rgb = labels.colorize(np.array([[0, 255]], dtype=np.uint8))
    assert rgb.shape == (1, 2, 3)
    assert tuple(rgb[0, 0]) == tuple(labels.PALETTE[0]) and tuple(rgb[0, 1]) == (0, 0, 0)


def test_out_of_range_ids_raise():
    with pytest.raises(ValueError, match="nyu40"):
        labels.nyu40_to_class(np.array([-1]))
