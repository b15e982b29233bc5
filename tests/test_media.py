"""What a person watches: GPS rollout videos and the learning curve, in the run directory and
TensorBoard (read back with TensorBoard's own event reader); the youBot's tracking camera."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from gps_idg import envs, monitor, run
from ci_settings import CI_GPS, sets

ROOT = Path(__file__).resolve().parents[1]

# A CI-sized traj_opt-free MDGPS run with a video at iterations 0 and 2 (video_every=2, 3 iterations).
SMALL = sets(CI_GPS, {"task.T": 16, "task.train_conditions": (0, 1), "gps.iterations": 3,
                   "gps.num_samples": 2, "gps.sstep.iterations": 100, "gps.dynamics.prior.max_clusters": 2,
                   "gps.policy_prior.gmm.max_clusters": 2, "gps.eval_noisy_rollouts": 0, "gps.video_every": 2})


@pytest.fixture(scope="module")
def media_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "m"
    assert run.main(["--quiet", str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out), *SMALL]) == 0
    return out


def test_run_directory_has_videos_and_learning_curve(media_run):
    import imageio.v2 as imageio

    assert sorted(p.name for p in (media_run / "videos").iterdir()) == ["iteration_000.mp4", "iteration_002.mp4"]
    reader = imageio.get_reader(media_run / "videos" / "iteration_002.mp4")
    frames = [f for f in reader]
    assert len(frames) == 17 and frames[0].shape == (240, 320, 3)
    png = imageio.imread(media_run / "learning_curve.png")
    assert png.shape[0] > 200 and png.shape[1] > 400 and png[..., :3].std() > 5


def test_tensorboard_holds_the_video_and_the_learning_curve(media_run):
    from PIL import Image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(media_run / "tb"), size_guidance={"images": 0})
    acc.Reload()
    images = acc.Tags()["images"]
    assert "gps/video" in images and "gps/learning_curve" in images
    videos = acc.Images("gps/video")
    assert [v.step for v in videos] == [0, 2]
    gif = Image.open(io.BytesIO(videos[-1].encoded_image_string))
    assert gif.format == "GIF" and gif.size == (320, 240) and gif.n_frames == 9  # every second of 17
    assert videos[-1].width == 320 and videos[-1].height == 240
    assert len(videos[-1].encoded_image_string) < 1_000_000
    curve = acc.Images("gps/learning_curve")
    assert len(curve) == 1 and curve[0].step == 3
    assert Image.open(io.BytesIO(curve[0].encoded_image_string)).format == "PNG"
    for tag in images:
        assert monitor.media_tag_is_documented(tag), tag


def test_undocumented_media_tags_are_refused(tmp_path):
    mon = monitor.Monitor(tmp_path / "tb")
    try:
        with pytest.raises(KeyError, match="MEDIA_TAGS"):
            mon.video("gps/not_a_tag", np.zeros((2, 8, 8, 3), dtype=np.uint8))
    finally:
        mon.close()


def test_docs_list_every_media_tag():
    text = (ROOT / "docs/tensorboard.md").read_text()
    for tag in monitor.MEDIA_TAGS:
        assert f"`{tag}`" in text, tag


def test_youbot_video_camera_tracks_the_base_with_the_goal_in_view():
    """The tracking camera moves with the base: the robot stays at the same place in the frame
    wherever it is, and the goal marker (orange) is in view from the start."""
    from gps_idg import media

    env = envs.make("youbot", condition=0)
    assert env.video_camera == "track"
    X = np.zeros((2, env.dX))
    X[1, :2] = [1.0, 0.8]
    frames = media.render_states(env, X, 240, 320)
    assert frames.shape == (2, 240, 320, 3)

    def orange(frame):  # the chassis and the goal are orange: (R high, G mid, B low)
        f = frame.astype(int)
        return (f[..., 0] > 180) & (f[..., 1] > 80) & (f[..., 1] < 190) & (f[..., 2] < 90)

    centre = [np.argwhere(orange(f)[60:200, 100:220]).mean(0) for f in frames]  # the robot, mid-frame
    assert np.linalg.norm(centre[0] - centre[1]) < 20  # (a fixed camera would move it ~70 px)
    data = env.physics.named.data
    offsets = []
    for x in X:
        env.set_state(x)
        offsets.append(data.cam_xpos["track"] - data.xpos["base"])
    np.testing.assert_allclose(offsets[0], offsets[1], atol=1e-9)  # the camera follows the base
    assert orange(frames[0])[:, 220:].sum() > 10 or orange(frames[0])[:60].sum() > 10  # the goal off-centre
