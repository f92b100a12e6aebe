"""Reference annotations given in one frame's camera (issue 31, deliverable 4): `annotate --from-file`
lines {"video_id", "image_id", "R" (cam_from_obj), "t"?, "extent"?} are carried into the reconstruction's
world by that frame's camera, whatever its gauge; without a centre and extent the box is fitted."""

import json

import numpy as np
import pytest
from tools_fixtures import clustered_workspace

from every9d.errors import InputError
from every9d.pipeline.poses import recon_cameras
from every9d.pipeline.simulation import load_ground_truth_sequence, simulated_annotation
from every9d.pipeline.stages import import_annotations, pending_references


def _truth(ws, vid):
    frames, cameras = recon_cameras(ws, vid)
    T, extent = simulated_annotation(load_ground_truth_sequence(ws, vid), frames, cameras)
    return frames, cameras, T, extent


def test_a_pose_in_a_frames_camera_lands_in_the_reconstruction_world(tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    a, b = (r.video_id for r in pending_references(ws)[:2])
    lines = []
    for vid, full in ((a, False), (b, True)):
        frames, cameras, T, extent = _truth(ws, vid)
        k = len(frames) // 2
        cam_from_obj = cameras[k].cam_from_world @ T
        line = {"video_id": vid, "image_id": f"{vid}/{int(frames[k])}", "R": cam_from_obj.R.tolist()}
        if full:
            line.update(t=cam_from_obj.t.tolist(), extent=extent.tolist())
        lines.append(line)
    f = tmp_path / "refs.jsonl"
    f.write_text("".join(json.dumps(x) + "\n" for x in lines))
    assert import_annotations(ws, f, "orienter") == (2, [])
    for vid, full in ((a, False), (b, True)):
        _, _, T, extent = _truth(ws, vid)
        ann = ws.annotation(vid)
        np.testing.assert_allclose(ann.world_from_obj.R, T.R, atol=1e-9)  # the orientation, exactly
        if full:
            np.testing.assert_allclose(ann.world_from_obj.t, T.t, atol=1e-9)
            np.testing.assert_allclose(ann.extent, extent, atol=1e-9)
        else:  # the box fitted to the masked cloud in that orientation: close to the true one
            size = float(np.linalg.norm(extent))
            assert np.linalg.norm(ann.world_from_obj.t - T.t) < 0.15 * size
            np.testing.assert_allclose(ann.extent, extent, rtol=0.3)
        assert ann.source == "file:refs.jsonl" and ws.decision(1, vid).reason == "reference (annotated)"


def test_camera_lines_that_cannot_be_placed_are_named(tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    vid = pending_references(ws)[0].video_id
    eye = np.eye(3).tolist()
    f = tmp_path / "refs.jsonl"
    for line, needle in (
        ({"video_id": vid, "image_id": "other/3", "R": eye}, f"image_id must be '{vid}/<frame number>'"),
        ({"video_id": vid, "image_id": f"{vid}/3", "R": eye, "t": [0, 0, 1]}, "give both t and extent"),
        ({"video_id": vid, "image_id": f"{vid}/x", "R": eye}, "image_id must be"),
    ):
        f.write_text(json.dumps(line) + "\n")
        with pytest.raises(InputError, match=f"{f}:1: {needle}"):
            import_annotations(ws, f)
    f.write_text(json.dumps({"video_id": vid, "image_id": f"{vid}/9999", "R": eye}) + "\n")
    n, notes = import_annotations(ws, f)
    assert n == 0 and "frame 9999 has no camera in its reconstruction" in notes[0] and ws.annotation(vid) is None
