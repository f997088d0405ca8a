"""The PhotoModeler-export converter of benchmarks/dbat_compare.py on a tiny export written
here: the parser finds camera, images, orientations and measurements, and the written
project converts pixels to photo coordinates (y up) with DBAT's backward distortion."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

import krarup

SCRIPT = Path(__file__).parent.parent / "benchmarks" / "dbat_compare.py"

EXPORT = """Bundle Soln
 0.000500 20 1000 800
 1.00000  0.10000 10.00000 100.00000 100.00000 100.00000 20.00000 20.00000 20.00000
 20.0000  5.0000  4.0000 10.00000 8.00000 1e-3 0 0 2e-4 -1e-4
 0.00000  0.05315  0.07798 0.500000 0.500000 0.001000 0.000100 0.000100 0.001000 0.001000
   0 images/a.jpg
   0  1.000  2.000 10.000  30.000   -1.000    2.000
   0   0.9666   1.3762   0.1738   0.0050   0.0303   0.0438

   0 20.000  5.000  4.000 10.00000 8.00000 0 0 0 0 0
   0  0.00000  0.05315  0.07798 0.500000 0.500000 0.001000 0.000100 0.000100 0.001000 0.001000

     317 -174.92251   83.83903   -0.38513   0.018540   0.018414   0.038846

   0      317 600.0000 300.0000  0.50000  0.50000
"""


@pytest.fixture(scope="module")
def dbat():
    spec = importlib.util.spec_from_file_location("dbat_compare", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_export_is_parsed(dbat, tmp_path):
    path = tmp_path / "tiny-pmexport.txt"
    path.write_text(EXPORT)
    pm = dbat.read_pmexport(path)
    assert pm["camera"]["c"] == 20.0 and pm["camera"]["pixel"] == pytest.approx(0.01)
    assert pm["camera"]["distortion"] == [1e-3, 0.0, 0.0, 2e-4, -1e-4]
    assert pm["images"] == {"0": "a"}
    # X0 Y0 Z0 kappa phi omega in the export; omega phi kappa in krarup's order.
    assert pm["orientations"]["0"] == (1.0, 2.0, 10.0, 2.0, -1.0, 30.0)
    assert pm["measurements"] == [("0", "317", 600.0, 300.0, 0.5)]


def test_the_project_has_photo_coordinates_with_the_backward_correction(dbat, tmp_path):
    path = tmp_path / "tiny-pmexport.txt"
    path.write_text(EXPORT)
    pm = dbat.read_pmexport(path)
    control = [("317", 10.0, 20.0, 0.5, 0.01, 0.01, 0.02)]
    folder = tmp_path / "project"
    pix, sigma_ref = dbat.write_project(pm, control, folder, "export")
    assert (pix, sigma_ref) == (pytest.approx(0.01), pytest.approx(0.005))
    obs = (folder / "observations.csv").read_text().splitlines()[1].split(",")
    x, y = 600 * 0.01 - 5.0, 4.0 - 300 * 0.01  # mm about the principal point, y up
    r2 = x * x + y * y
    k1, p1, p2 = 1e-3, 2e-4, -1e-4
    want_x = x + x * k1 * r2 + p1 * (r2 + 2 * x * x) + 2 * p2 * x * y
    want_y = y + y * k1 * r2 + p2 * (r2 + 2 * y * y) + 2 * p1 * x * y
    assert float(obs[2]) == pytest.approx(want_x, abs=1e-12)
    assert float(obs[3]) == pytest.approx(want_y, abs=1e-12)
    assert float(obs[4]) == pytest.approx(0.005)
    # The files are a valid project; one control point is too little datum, and says so.
    with pytest.raises(krarup.GeometryError, match="no datum"):
        krarup.read_project(folder)
