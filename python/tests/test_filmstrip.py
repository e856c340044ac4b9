import numpy as np
import pytest
from PIL import Image

from pearl_sim.cli import main
from pearl_sim.common import PearlSimError
from pearl_sim.filmstrip import LABEL_H, contact_sheet, pick_evenly, read_frames, tiled_animation


def _gif(path, colours):
    """A GIF whose i-th frame is a flat 32 x 32 image of colours[i]."""
    ims = [Image.new("RGB", (32, 32), c) for c in colours]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=100, loop=0)
    return path


def test_pick_evenly_keeps_first_and_last():
    assert pick_evenly(10, 4) == [0, 3, 6, 9]
    assert pick_evenly(3, 8) == [0, 1, 2]
    assert pick_evenly(5, 1) == [4]
    assert pick_evenly(0, 3) == []


def test_contact_sheet_rows_hold_the_chosen_frames(tmp_path):
    red, green, blue = (255, 0, 0), (0, 255, 0), (0, 0, 255)
    a = _gif(tmp_path / "a.gif", [red, green, blue])
    b = _gif(tmp_path / "b.gif", [blue] * 5)
    assert len(read_frames(a)) == 3
    sheet = contact_sheet([a, b], frames=2, size=16)
    assert sheet.shape == (2 * (LABEL_H + 16), 32, 3)
    row_a = sheet[LABEL_H:LABEL_H + 16]
    assert tuple(row_a[8, 8]) == red and tuple(row_a[8, 24]) == blue  # first and last frame
    row_b = sheet[2 * LABEL_H + 16:]
    assert tuple(row_b[8, 8]) == blue


def test_tiled_animation_holds_the_last_frame_of_shorter_videos(tmp_path):
    a = _gif(tmp_path / "a.gif", [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0)])
    b = _gif(tmp_path / "b.gif", [(10, 10, 10), (200, 200, 200)])
    anim = tiled_animation([a, b], size=8, stride=1)
    assert len(anim) == 4 and anim[0].shape == (8, 16, 3)
    assert tuple(anim[3][4, 12]) == (200, 200, 200)
    assert len(tiled_animation([a, b], size=8, stride=2)) == 2


def test_cli_writes_png_and_gif_and_rejects_bad_input(tmp_path, capsys):
    a = _gif(tmp_path / "ep_ok.gif", [(255, 0, 0), (0, 255, 0)])
    out, gif = tmp_path / "sheet.png", tmp_path / "tiles.gif"
    assert main(["filmstrip", str(a), str(a), "--out", str(out), "--gif", str(gif), "--size", "24"]) == 0
    assert Image.open(out).size == (8 * 24, 2 * (LABEL_H + 24))
    assert Image.open(gif).n_frames == 1  # two frames, stride 4
    bad = tmp_path / "not_a_video.gif"
    bad.write_bytes(b"nope")
    assert main(["filmstrip", str(bad), "--out", str(out)]) == 2
    assert "cannot read video" in capsys.readouterr().err
    with pytest.raises(PearlSimError):
        contact_sheet([], frames=2, size=8)
