"""`tdcr model`: placeholder until kinematics land."""
def run_model(robot, q_mm):
    raise NotImplementedError
