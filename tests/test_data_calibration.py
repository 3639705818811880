import json

import numpy as np
import pytest

from mambavo.data import Camera, load_calibration, read_K, save_calibration
from mambavo.data.calibration import parse_yaml

EUROC_SENSOR = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""

ORBSLAM = """%YAML:1.0
Camera.fx: 517.306408
Camera.fy: 516.469215
Camera.cx: 318.643040
Camera.cy: 255.313989
Camera.k1: 0.262383
Camera.k2: -0.953104
Camera.p1: -0.005358
Camera.p2: 0.002628
Camera.k3: 1.163314
Camera.width: 640
Camera.height: 480
"""


def test_euroc_sensor_yaml(tmp_path):
    p = tmp_path / "sensor.yaml"
    p.write_text(EUROC_SENSOR)
    cam = load_calibration(p)
    assert cam == Camera((458.654, 457.296, 367.215, 248.375), 752, 480, "radtan",
                         (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
    tbs = np.array(parse_yaml(EUROC_SENSOR)["T_BS"]["data"]).reshape(4, 4)
    assert tbs[0, 3] == pytest.approx(-0.0216401454975) and tbs[3, 3] == 1.0


def test_orbslam_style(tmp_path):
    p = tmp_path / "TUM1.yaml"
    p.write_text(ORBSLAM)
    cam = load_calibration(p)
    assert cam.width == 640 and cam.fx == 517.306408 and len(cam.distortion) == 5


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
@pytest.mark.parametrize("cam", [
    Camera((320, 320, 320, 240), 640, 480),
    Camera((190.9, 190.8, 254.9, 256.8), 512, 512, "equidistant", (0.003, 0.0007, -0.002, 0.0002)),
])
def test_save_load_round_trip(tmp_path, suffix, cam):
    p = tmp_path / f"calib{suffix}"
    save_calibration(p, cam)
    assert load_calibration(p) == cam


def test_alternative_keys(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("K:\n- [500, 0, 320]\n- [0, 501, 240]\n- [0, 0, 1]\nwidth: 640\nheight: 480\n")
    assert load_calibration(p).intrinsics == (500, 501, 320, 240)
    p.write_text("K: [[500, 0, 320], [0, 501, 240], [0, 0, 1]]\nresolution: [640, 480]\n"
                 "distortion_model: fisheye\ndistortion: [0.1, 0.01, 0, 0]\n")
    assert load_calibration(p).distortion_model == "equidistant"


def test_bad_calibration_files(tmp_path):
    p = tmp_path / "c.yaml"
    with pytest.raises(FileNotFoundError):
        load_calibration(p)
    p.write_text("width: 640\nheight: 480\n")
    with pytest.raises(ValueError, match="intrinsics"):
        load_calibration(p)
    p.write_text("intrinsics: [1, 2, 3]\nwidth: 640\nheight: 480\n")
    with pytest.raises(ValueError, match="4 values"):
        load_calibration(p)
    p.write_text("intrinsics: [1, 2, 3, 4]\n")
    with pytest.raises(ValueError, match="image size"):
        load_calibration(p)
    p.write_text("intrinsics: [1, 2, 3, 4\nwidth: 640\n")
    with pytest.raises(ValueError, match=r"c\.yaml:1: unterminated"):
        load_calibration(p)
    p.write_text("width: 640\n  height: 480\n")
    with pytest.raises(ValueError, match=r"c\.yaml:2: inconsistent indentation"):
        load_calibration(p)
    p.write_text("width 640\n")
    with pytest.raises(ValueError, match=r"c\.yaml:1: expected 'key: value'"):
        load_calibration(p)
    p.write_text("intrinsics: [1, 1, 0, 0]\nwidth: 4\nheight: 4\ndistortion_model: radtan\n"
                 "distortion: [0.1]\n")
    with pytest.raises(ValueError, match=r"c\.yaml: .*coefficients"):
        load_calibration(p)
    j = tmp_path / "c.json"
    j.write_text('{"width": 640,\n "height": }')
    with pytest.raises(ValueError, match=r"c\.json:2: invalid JSON"):
        load_calibration(j)
    j.write_text(json.dumps([1, 2]))
    with pytest.raises(ValueError, match="mapping"):
        load_calibration(j)


def test_read_K(tmp_path):
    p = tmp_path / "K.txt"
    p.write_text("500 0 320\n0 501 240\n0 0 1\n")
    assert np.allclose(read_K(p), [[500, 0, 320], [0, 501, 240], [0, 0, 1]])
    p.write_text("500 501 320 240\n")
    assert read_K(p)[1, 1] == 501
    p.write_text("500 0 320\n0 501\n")
    with pytest.raises(ValueError, match=r"K\.txt:2"):
        read_K(p)
