"""The integrator's bring-up: the session that opens a cell's drivers for a person with every motion
through SafeArm, its touches and fits (`session`), the hand-eye calibration (`handeye/`), and the camera
view with the cell's geometry drawn in (`camera_view`). Above the runtime, which imports none of it."""
