"""Job of the grasp tests' small problem."""

from plans.job import ExpertSpec, Job, MoldSpec, PlySpec


def small_job(stages=3, edges=None):
    """An 8 x 8 cm ply on the sphere reference mold, 1 cm links, ``stages`` stages."""
    return Job(
        name="small",
        mold=MoldSpec(builtin="sphere"),
        ply=PlySpec(0.08, 0.08, 0.01),
        expert=ExpertSpec(n_stages=stages, grasp_edges=edges),
    )
