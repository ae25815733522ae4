"""Print the frame chain of a worked example (the seed paper's phantom geometry).

A sagittal FOV rotated 15 degrees about the slice axis, off-centre by (19.3, 21.0, 10) mm,
a tracking camera with a rotated cross-calibration, and a 60 degree rotation about the
scanner's xy-axis plus 10 mm on every axis. Checks that a marker-fixed point keeps its
logical coordinates under the prospectively updated slice.
"""

from __future__ import annotations

import numpy as np
import torch

from mocorecon import Transform
from mocorecon.geometry import (
    device_motion,
    logical_cross_calibration,
    logical_motion,
    prospective_updates,
)
from mocorecon.geometry.siemens import slice_matrix_from_siemens


def main() -> int:
    torch.set_printoptions(precision=4, sci_mode=False)
    S0 = slice_matrix_from_siemens([1.0, 0.0, 0.0], np.deg2rad(15.0), [19.3, 21.0, 10.0])
    X = Transform.from_euler("xyz", torch.tensor([0.3, -0.2, 1.2], dtype=torch.float64),
                             t=torch.tensor([5.0, -120.0, 40.0], dtype=torch.float64))
    axis = torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    A_patient = Transform.from_axis_angle(axis, torch.tensor(np.deg2rad(60.0)),
                                          t=torch.tensor([10.0, 10.0, 10.0], dtype=torch.float64))
    P_ref = Transform.from_euler("z", torch.tensor([0.4], dtype=torch.float64),
                                 t=torch.tensor([0.0, 30.0, -50.0], dtype=torch.float64))
    P_t = X.inverse() @ A_patient @ X @ P_ref  # marker pose after the motion, device frame
    Y = logical_cross_calibration(Transform.from_matrix(S0), X)
    B = logical_motion(Y, device_motion(P_t, P_ref))
    print("S0 = logical_from_patient (Siemens sagittal, 15 deg in-plane, offsets 19.3/21/10 mm):")
    print(S0)
    print("X = patient_from_device:\n", X.matrix)
    print("Y = S0 X (Eq. 3):\n", Y.matrix)
    print("B = Y A_dev Y^-1 (Eq. 5), motion in the logical frame:\n", B.matrix)
    upd = prospective_updates(S0, X, Transform.from_matrix(torch.stack([P_ref.matrix, P_t.matrix])), P_ref)
    marker_point = torch.tensor([12.0, -3.0, 7.0], dtype=torch.float64)
    pts = X.apply(Transform.from_matrix(torch.stack([P_ref.matrix, P_t.matrix])).apply(marker_point))
    u = Transform.from_matrix(upd.logical_from_patient[:, 0]).apply(pts)
    print("marker point in the updated logical frame at t_ref and t:\n", u)
    ok = torch.allclose(u[0], u[1], atol=1e-9) and torch.allclose(upd.logical_motion[1, 0], B.matrix)
    print("self-check:", "OK" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
