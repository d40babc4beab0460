"""The order of the gallery's stories: one line per story; a script not listed comes last, by name."""

STORIES = [
    "kalman_w2_program.py",
    "kalman_recovery.py",
    "bures_geometry.py",
    "gsf_bound_gap.py",
    "ngsf_optimum.py",
    "w2map_cubic_study.py",
    "mixture_noise_reduction.py",
    "mixture_w2_plan.py",
    "run_filter_tracking.py",
    "etpf_coupling.py",
    "robust_kalman.py",
    "duffing_small.py",
]


class StoryOrder:
    """sphinx-gallery's ``within_subsection_order``: sort key of an example file name."""

    def __init__(self, src_dir):
        self.src_dir = src_dir

    def __call__(self, filename):
        name = str(filename).rsplit("/", 1)[-1]
        return (STORIES.index(name), "") if name in STORIES else (len(STORIES), name)

    def __repr__(self):  # sphinx-gallery compares configurations by repr between builds
        return "StoryOrder()"
