"""Soft-body mechanics, actuation and virtual motion capture.

* ``joint``/``bellows``: the continuum joint as a reduced model (three bellows as elastic
  elements between two rigid frames, a one-sided cable, payload, pushes; Newton on the top
  frame's 6 DOF) and the deformed inner surface of each bellows for the optics.
* ``bellows_hifi``: high-fidelity bellows meshes from the thin-shell model of one bellows (the
  calibration's), driven by the reduced state (``episode.joint_mesh = "shell"``).
* ``shell``/``shell_mesh``/``membrane``: thin-shell finite elements (Yeoh membrane energy,
  hinge bending, cavity pressure or volume control, sparse Newton) and the 2 x 2 membrane robot.
* ``actuation``: pressure sequences (train and test families) through a valve lag; payloads.
* ``mocap``: the virtual Vicon (placement in the lab, noise, gaps).

MuJoCo-MJX style: frozen static models, separate states, ``step(model, state, inputs)``.
"""

#: public name -> (submodule of softsense.sim, attribute): imported on first use, so that
#: ``import softsense.sim.joint`` does not pay for the shell FEM's scipy.sparse (PEP 562)
_EXPORTS = {
    'Actuation': ('actuation', 'Actuation'),
    'ActuationConfig': ('actuation', 'ActuationConfig'),
    'actuation_sequence': ('actuation', 'actuation_sequence'),
    'actuation_config': ('actuation', 'actuation_config'),
    'BellowsLaws': ('bellows', 'BellowsLaws'),
    'BellowsSamples': ('bellows', 'BellowsSamples'),
    'bellows_end_frames': ('bellows', 'bellows_end_frames'),
    'fit_bellows_laws': ('bellows', 'fit_bellows_laws'),
    'laws_to_config': ('bellows', 'laws_to_config'),
    'ShellBellows': ('bellows_hifi', 'ShellBellows'),
    'ShellBellowsState': ('bellows_hifi', 'ShellBellowsState'),
    'make_shell_bellows': ('bellows_hifi', 'make_shell_bellows'),
    'shell_bellows_rest_state': ('bellows_hifi', 'shell_bellows_rest_state'),
    'shell_chamber_meshes': ('bellows_hifi', 'shell_chamber_meshes'),
    'JointInputs': ('joint', 'JointInputs'),
    'JointModel': ('joint', 'JointModel'),
    'JointRun': ('joint', 'JointRun'),
    'JointState': ('joint', 'JointState'),
    'bellows_lengths': ('joint', 'bellows_lengths'),
    'bellows_twists': ('joint', 'bellows_twists'),
    'joint_chamber_meshes': ('joint', 'joint_chamber_meshes'),
    'joint_marker_positions': ('joint', 'joint_marker_positions'),
    'joint_model': ('joint', 'joint_model'),
    'joint_rest_state': ('joint', 'joint_rest_state'),
    'run_joint_sequence': ('joint', 'run_joint_sequence'),
    'solve_equilibrium': ('joint', 'solve_equilibrium'),
    'joint_step': ('joint', 'step'),
    'MembraneInputs': ('membrane', 'MembraneInputs'),
    'MembraneModel': ('membrane', 'MembraneModel'),
    'MembraneState': ('membrane', 'MembraneState'),
    'membrane_model': ('membrane', 'membrane_model'),
    'membrane_chamber_meshes': ('membrane', 'membrane_chamber_meshes'),
    'membrane_frame_markers': ('membrane', 'membrane_frame_markers'),
    'membrane_lids': ('membrane', 'membrane_lids'),
    'membrane_marker_positions': ('membrane', 'membrane_marker_positions'),
    'membrane_rest_state': ('membrane', 'membrane_rest_state'),
    'membrane_sheet': ('membrane', 'membrane_sheet'),
    'membrane_volumes': ('membrane', 'membrane_volumes'),
    'membrane_step': ('membrane', 'step'),
    'MocapConfig': ('mocap', 'MocapConfig'),
    'MocapResult': ('mocap', 'MocapResult'),
    'mocap_config': ('mocap', 'mocap_config'),
    'virtual_mocap': ('mocap', 'virtual_mocap'),
    'ShellInputs': ('shell', 'ShellInputs'),
    'ShellModel': ('shell', 'ShellModel'),
    'ShellState': ('shell', 'ShellState'),
    'ShellStepResult': ('shell', 'ShellStepResult'),
    'SolverCache': ('shell', 'SolverCache'),
    'SolverOptions': ('shell', 'SolverOptions'),
    'Yeoh': ('shell', 'Yeoh'),
    'cavity_volumes': ('shell', 'cavity_volumes'),
    'make_shell_model': ('shell', 'make_shell_model'),
    'shell_energy': ('shell', 'shell_energy'),
    'shell_rest_state': ('shell', 'shell_rest_state'),
    'shell_step': ('shell', 'shell_step'),
    'solve_static': ('shell', 'solve_static'),
    'ChamberMesh': ('shell_mesh', 'ChamberMesh'),
    'TriMesh': ('shell_mesh', 'TriMesh'),
    'is_closed_oriented': ('shell_mesh', 'is_closed_oriented'),
    'mesh_volume': ('shell_mesh', 'mesh_volume'),
}

__all__ = [
    # actuation
    "Actuation", "ActuationConfig", "actuation_sequence", "actuation_config",
    # joint
    "JointInputs", "JointModel", "JointRun", "JointState", "joint_step", "joint_rest_state", "joint_model",
    "run_joint_sequence", "solve_equilibrium", "joint_marker_positions", "bellows_lengths", "bellows_twists",
    "BellowsLaws", "BellowsSamples", "fit_bellows_laws", "laws_to_config", "bellows_end_frames",
    "joint_chamber_meshes", "ShellBellows", "ShellBellowsState", "make_shell_bellows", "shell_bellows_rest_state",
    "shell_chamber_meshes",
    # membrane
    "MembraneInputs", "MembraneModel", "MembraneState", "membrane_step", "membrane_model", "membrane_rest_state",
    "membrane_marker_positions", "membrane_frame_markers", "membrane_lids", "membrane_chamber_meshes", "membrane_volumes",
    "membrane_sheet",
    # shell core
    "Yeoh", "ShellModel", "ShellState", "ShellInputs", "ShellStepResult", "SolverOptions", "SolverCache",
    "make_shell_model", "shell_rest_state", "shell_step", "solve_static", "shell_energy", "cavity_volumes",
    "ChamberMesh", "TriMesh", "mesh_volume", "is_closed_oriented",
    # mocap
    "MocapConfig", "MocapResult", "mocap_config", "virtual_mocap",
]


def __getattr__(name: str):
    try:
        mod, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'softsense.sim' has no attribute {name!r}") from None
    import importlib

    value = getattr(importlib.import_module(f"softsense.sim.{mod}"), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
