"""Tests of the completion of the final masks over untextured object parts (complete.py)."""

from __future__ import annotations

import numpy as np
import pytest

from nudgeseg.perception.complete import (
    CompletionConfig,
    complete_untextured,
    texture_energy,
    untextured_level,
)
from nudgeseg.perception.loop import ADDITIONS, NudgeSegConfig

H, W = 120, 160


def _scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A textured table, a box whose left part is printed (textured) and whose right
    part is a uniform face, and a segment over the printed part only.

    Returns the image, the segment labels, the box's true mask and the table mask
    (everything farther than 20 px from the box)."""
    rng = np.random.default_rng(seed)
    img = rng.integers(40, 220, (H, W)).astype(np.uint8)  # the table's texture
    box = np.zeros((H, W), bool)
    box[40:80, 40:110] = True
    printed = np.zeros((H, W), bool)
    printed[40:80, 40:85] = True
    img[printed] = rng.integers(0, 255, int(printed.sum())).astype(np.uint8)
    img[box & ~printed] = 60  # the untextured face
    labels = np.zeros((H, W), np.uint16)
    labels[printed] = 1
    table = np.ones((H, W), bool)
    table[20:100, 20:130] = False
    return img, labels, box, table


def test_the_untextured_face_of_a_segmented_object_joins_its_segment() -> None:
    img, labels, box, table = _scene()
    cfg = CompletionConfig(reach_px=30.0)
    out = complete_untextured(img, labels, table, config=cfg)
    seg = out == 1
    # The face (25 px wide) is filled, up to the window's rim where the texture energy
    # still sees the table's edge ...
    face = box.copy()
    face[:, :85] = False
    assert np.count_nonzero(seg & face) >= 0.8 * np.count_nonzero(face)
    # ... and no textured table pixel joins.
    assert np.count_nonzero(seg & ~box) <= 0.02 * np.count_nonzero(box)
    # The segment's own pixels stay as they were.
    assert np.all(out[labels == 1] == 1)


def test_reach_bounds_how_far_a_segment_grows() -> None:
    img, labels, box, table = _scene()
    out = complete_untextured(img, labels, table, config=CompletionConfig(reach_px=8.0))
    grown = (out == 1) & (labels == 0)
    assert grown.any()
    cols = np.nonzero(grown)[1]
    assert cols.max() <= 84 + 8


def test_a_uniform_table_switches_the_completion_off() -> None:
    img, labels, box, table = _scene()
    img = img.copy()
    img[~box] = 128  # nothing is textured but the print
    out = complete_untextured(img, labels, table, config=CompletionConfig(reach_px=30.0))
    np.testing.assert_array_equal(out, labels)
    assert untextured_level(texture_energy(img), table, config=CompletionConfig()) == 0.0


def test_untextured_regions_away_from_every_segment_stay_unlabelled() -> None:
    img, labels, box, table = _scene()
    img = img.copy()
    img[90:110, 120:150] = 200  # a uniform object that never moved, 10+ px from the box
    out = complete_untextured(img, labels, table, config=CompletionConfig(reach_px=30.0))
    assert not out[90:110, 120:150].any()


def test_a_face_between_two_segments_is_shared_by_distance() -> None:
    img, labels, box, table = _scene()
    labels = labels.copy()
    img = img.copy()
    img[40:80, 105:110] = np.random.default_rng(1).integers(0, 255, (40, 5))
    labels[40:80, 105:110] = 2
    out = complete_untextured(img, labels, table, config=CompletionConfig(reach_px=30.0))
    assert np.all(out[50:70, 87:93] == 1)
    assert np.all(out[50:70, 99:103] == 2)


def test_completion_off_and_empty_hypotheses_return_the_labels() -> None:
    img, labels, _, table = _scene()
    out = complete_untextured(img, labels, table, config=CompletionConfig(enabled=False))
    np.testing.assert_array_equal(out, labels)
    empty = np.zeros_like(labels)
    np.testing.assert_array_equal(complete_untextured(img, empty, table), empty)
    # Too little table to measure a level on: nothing changes.
    few = np.zeros_like(table)
    few[0, :10] = True
    np.testing.assert_array_equal(complete_untextured(img, labels, few), labels)


def test_texture_energy_of_a_step_edge() -> None:
    img = np.zeros((20, 20), np.uint8)
    img[:, 10:] = 100
    e = texture_energy(img, radius_px=0)
    assert e[10, 2] == 0.0
    assert e[10, 9] == pytest.approx(400.0) and e[10, 10] == pytest.approx(400.0)
    assert texture_energy(img, radius_px=2)[10, 9] == pytest.approx(160.0)


def test_bad_inputs_name_the_argument() -> None:
    img, labels, _, table = _scene()
    with pytest.raises(ValueError, match="table"):
        complete_untextured(img, labels, table[:-1])
    with pytest.raises(ValueError, match="labels"):
        complete_untextured(img, labels[:, :-1], table)
    with pytest.raises(ValueError, match="image"):
        complete_untextured(img.astype(np.float32), labels, table)
    with pytest.raises(ValueError, match="reach_px"):
        CompletionConfig(reach_px=-1.0)
    with pytest.raises(ValueError, match="table_fraction"):
        CompletionConfig(table_fraction=0.0)


def test_the_paper_config_has_no_completion() -> None:
    assert "complete-untextured" in ADDITIONS
    assert NudgeSegConfig().completion.enabled
    assert not NudgeSegConfig.paper().completion.enabled
    assert not NudgeSegConfig().without("complete-untextured").completion.enabled
