"""Co-simulation master: plant FMU + 1 kHz FRI joint-impedance controller + ball flight (issue 4).

Modules, in data-flow order:
    config.py                TOML config and scenarios          plan.py        planner output (plan.json, trajectory.csv)
    fmu_plant.py             plant side: FMI 2.0 CS / FMI 3.0 or 2.0 ME with master integrators (rk4_kernel.c, native.py)
    robot_model.py           controller's own model: gravity vector, joint inertias (CasADi)
    impedance_controller.py  FRI joint-impedance law (robot side)   pitch_client.py  FRI client playing the plan
    sensors.py, packet_loss.py, transport.py (+ can_*.py)       what lies between the two sides
    loop.py, fast_loop.py    the 1 kHz closed loop (Python blocks / compiled controller tick)
    payload_release.py       the ball's mass set to 0 in the plant at the release
    ball.py, metrics.py, figures.py, report.py, run.py, cli.py   results; `python -m cosim`
    sweep.py                 the plan under one model error at a time (`python -m cosim --sweep`, [sweep])
    reference_plant.py, synthetic_plan.py                        references and a stand-in plan (tests, benchmarks)
    kuka_joints.py           the plan's joint angles, velocities, torques in the KUKA axes' senses (A2, A3, A5), and
                             a run's fri_reference.csv ([controller] kuka_axes): for an FRI client of the real arm
"""
