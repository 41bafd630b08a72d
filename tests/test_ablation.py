"""The camera-dependence check (`regnet evaluate --swap-images`): which image each frame gets, and that an
expert blind to the camera shows no dependence while one that sees it does."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from regnet_pl.ablation import SwappedImages, camera_dependence
from regnet_pl.data.frame import DataError
from regnet_pl.data.rig import open_source
from regnet_pl.evaluation import main
from regnet_pl.metrics import COMPONENTS

REPO = Path(__file__).resolve().parents[1]
DRIVE = "2011_09_26/2011_09_26_drive_{:04d}_sync"
CSV = REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv"


def test_each_frame_gets_the_image_half_a_sequence_away(tiny_synthetic_root):
    source = open_source(tiny_synthetic_root / DRIVE.format(1))
    swapped = SwappedImages(source)
    assert len(swapped) == 3 and swapped.name == source.name and swapped.image_size == source.image_size
    for i, j in ((0, 1), (1, 2), (2, 0), (-1, 0)):
        own, got = source[i], swapped[i]
        assert np.array_equal(got.image, source[j].image) and not np.array_equal(got.image, own.image)
        assert np.array_equal(got.points, own.points) and got.frame_id == own.frame_id
        assert np.array_equal(got.T_cam_velo, own.T_cam_velo) and np.array_equal(got.K, own.K)
    with pytest.raises(IndexError, match="frame index 3 out of range for 3 frames"):
        swapped[3]


def test_a_one_frame_sequence_cannot_swap_images(tiny_synthetic_root):
    source = open_source(tiny_synthetic_root / DRIVE.format(1))

    class OneFrame:
        name, K, T_cam_velo, image_size = "one_frame_drive", source.K, source.T_cam_velo, source.image_size

        def __len__(self) -> int:
            return 1

        def __getitem__(self, index: int):
            return source[0]

    with pytest.raises(DataError, match="one_frame_drive: swapping camera images needs at least 2 frames"):
        SwappedImages(OneFrame())


def test_camera_dependence_ratios():
    own = {"single": {f"{c}_mean": 2.0 for c in COMPONENTS}, "filtered": None}
    swapped = {"single": {f"{c}_mean": 3.0 for c in COMPONENTS}, "filtered": None}
    own["single"]["z_m_mean"] = 0.0
    dep = camera_dependence([own], [swapped])
    assert dep["filtered"] is None
    assert dep["single"]["roll_deg"] == {"own": 2.0, "swapped": 3.0, "ratio": 1.5}
    assert dep["single"]["z_m"]["ratio"] is None


def _evaluate(cascade: Path, drive: Path, out: Path, *extra: str) -> dict:
    rc = main(["--cascade", str(cascade), "--data", str(drive), "--perturbations", str(CSV), "--passes", "2",
               "--out", str(out), "--no-mlflow", "--quiet", "--batch-size", "2", *extra])
    assert rc == 0
    return json.loads(out.read_text())


def test_an_expert_blind_to_the_camera_shows_no_dependence_and_one_that_sees_it_does(
        smoke_expert_ckpt, tiny_synthetic_root, tmp_path):
    checkpoint = torch.load(smoke_expert_ckpt, map_location="cpu", weights_only=True)
    # the RGB stream's first convolution zeroed: its output, and so the network's, no longer depends on the image
    checkpoint["state_dict"]["network.rgb.0.convs.0.weight"].zero_()
    blind = tmp_path / "blind.ckpt"
    torch.save(checkpoint, blind)
    drive = tiny_synthetic_root / DRIVE.format(2)
    results = {}
    for name, ckpt in (("sees", smoke_expert_ckpt), ("blind", blind)):
        cascade = tmp_path / f"{name}.yaml"
        cascade.write_text(f"name: {name}\nexperts: [{ckpt}]\n")
        results[name] = _evaluate(cascade, drive, tmp_path / f"{name}.json", "--swap-images")

    for res in results.values():
        swap = res["image_swap"]
        assert [s["name"] for s in swap["stages"]] == [s["name"] for s in res["stages"]]
        assert swap["wall_s"] > 0  # regression: the swapped run's time was in no field
        # stage 0 is H_init, the same decalibrations in both runs
        assert swap["stages"][0]["single"] == res["stages"][0]["single"]
        dep = swap["camera_dependence"]
        for mode in ("single", "filtered"):
            for c in COMPONENTS:
                assert dep[mode][c]["own"] == res["stages"][-1][mode][f"{c}_mean"]
                assert dep[mode][c]["swapped"] == swap["stages"][-1][mode][f"{c}_mean"]
    blind_dep = results["blind"]["image_swap"]["camera_dependence"]["single"]
    assert all(blind_dep[c]["ratio"] == pytest.approx(1.0, abs=1e-12) for c in COMPONENTS)
    sees_dep = results["sees"]["image_swap"]["camera_dependence"]["single"]
    assert any(abs(sees_dep[c]["ratio"] - 1.0) > 1e-6 for c in COMPONENTS)


def test_swap_images_is_a_cascade_option(tiny_synthetic_root, capsys):
    rc = main(["--method", "edge", "--swap-images", "--data", str(tiny_synthetic_root / DRIVE.format(2)),
               "--perturbations", str(CSV), "--no-mlflow"])
    assert rc == 2
    assert "--swap-images re-runs a cascade with swapped images: it needs --method cascade" in capsys.readouterr().err


def test_evaluation_reports_the_live_channels_of_each_stream_and_names_a_dead_one(
        smoke_expert_ckpt, tiny_synthetic_root, tmp_path, capsys):
    checkpoint = torch.load(smoke_expert_ckpt, map_location="cpu", weights_only=True)
    # what 3k steps at lr 1e-3 did to the bench's e1: no channel of the RGB stream's last block ever fires
    checkpoint["state_dict"]["network.rgb.4.convs.2.bias"].fill_(-1e3)
    dead = tmp_path / "dead.ckpt"
    torch.save(checkpoint, dead)
    cascade = tmp_path / "cascade.yaml"
    cascade.write_text(f"name: two\nexperts:\n  - {smoke_expert_ckpt}\n  - {{name: dead, checkpoint: {dead}}}\n")
    res = _evaluate(cascade, tiny_synthetic_root / DRIVE.format(2), tmp_path / "res.json")
    first, second = res["live_channels"]
    assert (first["stage"], second["stage"], second["name"]) == (1, 2, "dead")
    assert 0 < first["rgb"] <= 1 and 0 < first["depth"] <= 1
    assert second["rgb"] == 0 and second["depth"] > 0  # its depth input is the first stage's re-projection
    out = " ".join(capsys.readouterr().out.split())
    assert "dead rgb stream in stage 2 (dead): no channel" in out and "do not depend on the camera image" in out
    assert out.count("dead rgb stream") == 1 and "dead depth stream" not in out


def test_the_camera_dependence_table_names_the_stage_it_compares_regression():
    """With --refine edge the table's "final-stage" errors were the cascade's last stage, not the refine_edge
    stage printed above it."""
    import io

    from rich.console import Console

    from regnet_pl.report import print_camera_dependence

    row = {"own": 1.0, "swapped": 2.0, "ratio": 2.0}
    results = {"method": "cascade", "cascade": {"name": "offline"}, "refine": {"method": "edge"},
               "image_swap": {"stages": [{"name": "initial"}, {"name": "e5_1deg_0.1m"}],
                              "camera_dependence": {"single": {"angle_deg": row}, "filtered": None}}}
    out = io.StringIO()
    print_camera_dependence(results, Console(file=out, width=400))
    assert "last cascade stage (`e5_1deg_0.1m`, before refine_edge)" in " ".join(out.getvalue().split())


def test_the_camera_dependence_table_shows_the_filtered_errors_when_there_are_some():
    """The filtered row is the table's whenever the run filtered (the single-shot one only otherwise), in degrees and
    centimetres (mutation testing: forcing the single-shot row went without a failing test)."""
    import io

    from rich.console import Console

    from regnet_pl.report import print_camera_dependence

    def rows(own: float) -> dict:
        return {"angle_deg": {"own": own, "swapped": 2 * own, "ratio": 2.0},
                "translation_m": {"own": own / 10, "swapped": own / 5, "ratio": None}}

    for filtered, mode, shown in ((rows(0.25), "filtered", ("0.250°", "2.50 cm", "5.00 cm")),
                                  (None, "single", ("1.500°", "3.000°", "15.00 cm"))):
        results = {"method": "cascade", "cascade": {"name": "offline"}, "refine": None,
                   "image_swap": {"stages": [{"name": "initial"}, {"name": "e5"}],
                                  "camera_dependence": {"single": rows(1.5), "filtered": filtered}}}
        out = io.StringIO()
        print_camera_dependence(results, Console(file=out, width=400))
        text = " ".join(out.getvalue().split())
        assert f"camera dependence, {mode} mean errors of the last cascade stage (`e5`)" in text, text
        assert all(value in text for value in shown), text
        assert ("1.500°" in text) == (mode == "single"), text
