"""A tight-tolerance plant side without an FMU: the CasADi plant integrated by SUNDIALS CVODES.

Used as the reference the FMU integrators are measured against (benchmarks/bench_cosim.py:
state error of the closed loop). Same interface as cosim/fmu_plant.PlantSide, with the
plant's own names for inputs, outputs, parameters and start values (which are also the
project's FMU names).

Parameters: plant (model.Plant), output names (subset of plant.output_names), h, rtol/atol.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .fmu_plant import SimulationDiverged


class ReferencePlant:
    kind = "CasADi CVODES reference"
    integrator = "cvodes"

    def __init__(self, plant, input_names, output_names, h, tol: float = 1e-12):
        missing = [n for n in list(input_names) + list(output_names) if n not in plant.input_names + plant.output_names]
        if missing:
            raise ValueError(f"plant {plant.name} has no variables {missing}")
        self.plant, self.h = plant, float(h)
        self.input_names, self.output_names = list(input_names), list(output_names)
        self._u_idx = [plant.input_names.index(n) for n in input_names]
        self._y_idx = [plant.output_names.index(n) for n in output_names]
        dae = {"x": plant.x, "p": ca.vertcat(plant.u, plant.p), "ode": plant.xdot}
        self._F = ca.integrator("reference", "cvodes", dae, 0.0, self.h,
                                {"abstol": tol, "reltol": tol, "max_num_steps": 100000})
        self.inputs = np.zeros(len(input_names))
        self.outputs = np.zeros(len(output_names))
        self.time = 0.0
        self.substeps = None

    def reset(self, parameters: dict[str, float], start: dict[str, float]) -> None:
        self.p = self.plant.parameter_vector(parameters)
        self.x = self.plant.start_vector()
        for name, v in start.items():
            self.x[self.plant.state_index(name)] = v
        self.u = np.zeros(len(self.plant.input_names))
        self.time = 0.0
        self._update_outputs()

    def check_tunable(self, names: list[str]) -> None:
        """Every plant parameter may be set during the run here (PlantSide.check_tunable's counterpart)."""
        missing = [n for n in names if n not in self.plant.parameter_names]
        if missing:
            raise ValueError(f"plant {self.plant.name} has no parameters {missing}")

    def set_parameters(self, values: dict[str, float]) -> None:
        """Parameters changed during the run (a payload's release, cosim/payload_release.py)."""
        self.check_tunable(list(values))
        for name, v in values.items():
            self.p[self.plant.parameter_names.index(name)] = float(v)

    def _update_outputs(self):
        y = np.array(self.plant.output(self.x, self.u, self.p)).ravel()
        self.outputs[:] = y[self._y_idx]

    def set_inputs(self, u) -> None:
        self.inputs[:] = u
        self.u[self._u_idx] = u

    def step(self) -> None:
        try:
            self.x = np.array(self._F(x0=self.x, p=np.concatenate([self.u, self.p]))["xf"]).ravel()
        except RuntimeError as exc:
            raise SimulationDiverged(f"reference integration failed at t = {self.time:.4f} s: {exc}") from exc
        self.time += self.h
        self._update_outputs()

    def raw_calls(self):
        return None

    def close(self):
        pass
