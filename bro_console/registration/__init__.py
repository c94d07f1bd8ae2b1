"""Registration of the camera, the arm and the resection surface in one measured frame (issue 15).

- :mod:`~bro_console.registration.calibration`: the calibration file and solving it from its raw inputs;
- :mod:`~bro_console.registration.procedure`: measuring those inputs with a DvrkDriver and a camera;
- :mod:`~bro_console.registration.checks`: what the console shows and checks at session start.
"""
