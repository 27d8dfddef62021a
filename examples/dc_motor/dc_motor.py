"""A DC motor whose inertia is unknown: the model family of docs/models.md's example."""

import pac


def dc_motor(theta, plant):
    """theta: the hypothesis's parameters by name; plant: the scenario's [plant] table."""
    J, b = theta["J"], theta["b"]
    return pac.LinearModel(
        A=[[0.0, 1.0], [0.0, -b / J]],   # continuous time: dx = (A x + B u) dt + G dw
        B=[[0.0], [plant["K"] / J]],
        G=[[0.0], [1.0]],
        H=[[1.0, 0.0]],                  # y = H x + v
        states=("angle", "rate"), units=("deg", "deg/s"),
        reference="angle",               # the state the command sets; x_ref is 0 elsewhere
        control_unit="V")                # the unit of u: the motor voltage
