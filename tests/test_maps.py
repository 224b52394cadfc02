import cv2
import numpy as np
import pytest

from world.maps import MapError, generate_dungeon, load_map, load_occupancy, load_paper_png


def test_generator_is_deterministic_and_paper_like():
    a, b, c = generate_dungeon(5), generate_dungeon(5), generate_dungeon(6)
    assert np.array_equal(a.occupied, b.occupied) and np.array_equal(a.start_mask, b.start_mask)
    assert not np.array_equal(a.occupied, c.occupied)
    assert a.shape == (250, 250) and a.cell_size == 0.4
    fractions = [generate_dungeon(s).free_count / 250**2 for s in range(10)]
    assert 0.33 <= min(fractions) and max(fractions) <= 0.45


def test_paper_png_round_trip(tmp_path, dungeon):
    p = tmp_path / "m.png"
    dungeon.to_paper_png(p)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert img.shape == (500, 500) and set(np.unique(img)) == {127, 195, 208}
    m = load_paper_png(p)
    assert np.array_equal(m.occupied, dungeon.occupied) and np.array_equal(m.start_mask, dungeon.start_mask)


def test_min_pool_makes_mixed_blocks_occupied(tmp_path):
    img = np.full((40, 40), 195, np.uint8)
    img[:2, :] = 127
    img[1, 0] = 195  # a 2x2 block with 3 wall pixels and one free pixel -> wall
    img[20:24, 20:24] = 208
    p = tmp_path / "m.png"
    cv2.imwrite(str(p), img)
    m = load_paper_png(p)
    assert m.shape == (20, 20) and m.occupied[0].all() and not m.occupied[1].any()
    assert m.start_mask.sum() == 4


@pytest.mark.parametrize("problem", ["missing", "colour", "no_start", "disconnected", "values", "garbage"])
def test_bad_files_name_file_and_problem(tmp_path, problem):
    p = tmp_path / f"{problem}.png"
    img = np.full((40, 40), 195, np.uint8)
    img[20:24, 20:24] = 208
    if problem == "colour":
        col = np.zeros((40, 40, 3), np.uint8)
        col[..., 2] = 255
        cv2.imwrite(str(p), col)
    elif problem == "no_start":
        img[img == 208] = 195
        cv2.imwrite(str(p), img)
    elif problem == "disconnected":
        img[10, :] = 127
        img[11, :] = 127
        cv2.imwrite(str(p), img)
    elif problem == "values":
        cv2.imwrite(str(p), (np.arange(1600).reshape(40, 40) % 256).astype(np.uint8))
    elif problem == "garbage":
        p.write_bytes(b"not a png at all")
    with pytest.raises(MapError) as e:
        load_paper_png(p)
    msg = str(e.value)
    assert str(p) in msg and "\n" not in msg
    expected = {"missing": "not found", "colour": "colour", "no_start": "start region", "disconnected": "not connected",
                "values": "format", "garbage": "readable"}[problem]
    assert expected in msg


def test_plain_occupancy_npy_any_size(tmp_path):
    arr = np.zeros((30, 50), np.uint8)
    arr[0, :] = arr[-1, :] = 1
    p = tmp_path / "o.npy"
    np.save(p, arr)
    m = load_occupancy(p, cell_size=0.5)
    assert m.shape == (30, 50) and m.cell_size == 0.5 and m.start_mask.any()
    m2 = load_occupancy(p, cell_size=0.5, start_xy_m=(5.0, 5.0))
    assert m2.start_mask[10, 10]
    with pytest.raises(MapError, match="wall"):
        load_occupancy(p, cell_size=0.5, start_xy_m=(5.0, 0.1))
    with pytest.raises(MapError, match="cell-size"):
        load_map(p)
