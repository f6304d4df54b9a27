"""One control step of Vitrani et al. 2007: the instrument's two jaw echoes to a target image.

The instrument pose gives the two jaw/plane crossings (eq. 1), the features s2 (eq. 2) and the
command u = (w_y, d_dot, w_x, w_z) of the law (eq. 9); then the same step through the servo,
which also corrects the fulcrum (eq. 19) and moves the UR5.

    python examples/instrument_step.py
"""
import numpy as np

import usvs

sc = usvs.load_instrument_scenario("rotate180")  # target: the start image turned by 180 deg
servo = usvs.InstrumentServo(sc)
wMi, pose = servo.instrument_pose()  # the instrument in F_0 and in the probe frame F_P
M, _ = usvs.instrument_crossings(pose)  # (2, 3) jaw/plane crossings in F_P (m)
s = usvs.instrument_features(M, "s2")  # (x_Mbar, delta, y_Mbar, theta)
s_d = sc.target(0)["s2"]
error = usvs.instrument_feature_error(s, s_d, "s2")  # s - s_d, theta the short way round
u = usvs.instrument_control_law("s2", error, s[3], s[1], pose.d, pose.phi, sc.gain)
print(f"delta {s[1] * 1e3:.2f} mm, theta {np.degrees(s[3]):.1f} deg -> target {np.degrees(s_d[3]):.1f} deg")
print("law (eq. 9): u = " + ", ".join(f"{n} {v:+.4f}" for n, v in zip(("w_y", "d_dot", "w_x", "w_z"), u)))
record = servo.step(usvs.Measurement(0, None, (), points_m=M))
print("servo step:  u = " + ", ".join(f"{v:+.4f}" for v in record.u) + f" (gain adaptation rho {record.rho:.2f})")
