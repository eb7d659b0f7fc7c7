"""WGS-84 geodesy (controllers/geodesy.py): known points, round trips, homes km apart."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import geodesy as g

ZURICH = g.Geodetic(47.397742, 8.545594, 488.0)

# Reference ECEF values computed with pymap3d 3.2.0 (an independent implementation), metres
KNOWN_ECEF = [
    ((47.397742, 8.545594, 488.0), (4277551.16882223, 642764.6762141, 4672168.68556487)),
    ((-35.363261, 149.165230, 584.0), (-4471571.43842383, 2669270.75997999, -3671144.53675439)),
    ((0.0, 0.0, 0.0), (6378137.0, 0.0, 0.0)),
    ((89.9, -120.0, 10000.0), (-5593.42272713, -9688.0923516, 6366742.55187845)),
    ((-60.0, 179.9, -50.0), (-3197074.71749451, 5579.95369109, -5500433.83266845)),
]


@pytest.mark.parametrize("geo, ecef", KNOWN_ECEF)
def test_known_points(geo, ecef):
    np.testing.assert_allclose(g.geodetic_to_ecef(*geo), ecef, rtol=0, atol=0.01)
    lat, lon, alt = g.ecef_to_geodetic(np.array(ecef))
    # 1e-9 deg is 0.1 mm on the ground
    assert abs(lat - geo[0]) < 1e-9 and abs(alt - geo[2]) < 1e-3
    assert abs(math.remainder(lon - geo[1], 360.0)) * math.cos(math.radians(geo[0])) < 1e-9


def test_poles_and_equator_exactly():
    b = g.WGS84_A * (1 - g.WGS84_F)
    np.testing.assert_allclose(g.geodetic_to_ecef(90.0, 0.0, 0.0), [0.0, 0.0, b], atol=1e-6)
    lat, _, alt = g.ecef_to_geodetic(np.array([0.0, 0.0, -b - 100.0]))
    assert lat == -90.0 and abs(alt - 100.0) < 1e-6
    lat, lon, alt = g.ecef_to_geodetic(np.array([0.0, g.WGS84_A + 5.0, 0.0]))
    assert abs(lat) < 1e-12 and abs(lon - 90.0) < 1e-12 and abs(alt - 5.0) < 1e-6


def test_round_trip_seeded_points_and_heights():
    rng = np.random.default_rng(11)
    lat = rng.uniform(-89.5, 89.5, 2000)
    lon = rng.uniform(-180, 180, 2000)
    alt = rng.uniform(-500, 20000, 2000)
    lat2, lon2, alt2 = g.ecef_to_geodetic(g.geodetic_to_ecef(lat, lon, alt))
    assert np.max(np.abs(lat2 - lat)) < 1e-10
    assert np.max(np.abs(np.remainder(lon2 - lon + 180, 360) - 180)) < 1e-10
    assert np.max(np.abs(alt2 - alt)) < 1e-6


def test_ned_about_an_origin_known_values_and_round_trip():
    # pymap3d 3.2.0 geodetic2ned for the same points
    np.testing.assert_allclose(g.geodetic_to_ned(47.407742, 8.555594, 500.0, ZURICH),
                               [1111.92268308, 754.81364499, -11.85838297], atol=1e-6)
    np.testing.assert_allclose(g.geodetic_to_ned(47.5, 8.4, 300.0, ZURICH),
                               [11379.79151832, -10970.07455624, 207.5805615], atol=1e-6)
    rng = np.random.default_rng(5)
    p = rng.uniform(-20000, 20000, (500, 3)) * [1, 1, 0.05]
    np.testing.assert_allclose(g.geodetic_to_ned(*g.ned_to_geodetic(p, ZURICH), ZURICH), p, atol=1e-6)
    np.testing.assert_allclose(g.geodetic_to_ned(*ZURICH.__dict__.values(), ZURICH), 0.0, atol=1e-9)


def test_two_homes_km_apart_curvature_and_distances():
    # two vehicles on the ground (same height) 5 km east and 3 km north of the origin: their NED
    # separation is the straight chord; the far one lies below the origin's tangent plane by
    # ~d^2 / (2 R) (flat earth would put it at z = 0: a 2.7 m error)
    a = g.ned_to_geodetic(np.array([0.0, 5000.0, 0.0]), ZURICH)
    home_b = (ZURICH.lat_deg + 3000.0 / 111_200.0, ZURICH.lon_deg, ZURICH.alt_m)
    p_b = g.geodetic_to_ned(*home_b, ZURICH)
    assert abs(p_b[0] - 3000.0) < 20.0 and abs(p_b[1]) < 1e-6
    assert abs(p_b[2] - 3000.0 ** 2 / (2 * 6.37e6)) < 0.01
    # chord between them equals the ECEF distance (NED is a rigid transform of ECEF)
    d_ned = np.linalg.norm(p_b - g.geodetic_to_ned(*a, ZURICH))
    d_ecef = np.linalg.norm(g.geodetic_to_ecef(*home_b) - g.geodetic_to_ecef(*a))
    assert abs(d_ned - d_ecef) < 1e-6
    # the local verticals lean d / R apart: ned_rotation is a rotation by that angle
    R = g.ned_rotation(home_b[0], home_b[1], ZURICH)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.arccos(R[2, 2]) - 3000.0 / 6.37e6) < 1e-6


def test_parse_and_validation():
    assert g.Geodetic.parse("-35.363261, 149.165230, 584, 353") == g.Geodetic(-35.363261, 149.16523, 584.0)
    for bad in ("1,2", "a,b,c", "91,0,0", "0,181,0", "0,0,nan"):
        with pytest.raises(ValueError):
            g.Geodetic.parse(bad)
