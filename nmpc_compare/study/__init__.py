"""Monte Carlo comparison studies: definition, execution, results store, statistics, report.

    from nmpc_compare.study import Study, UniformBox, run_study, write_report
    study = Study(experiment="mine", system=make_system, reward=make_reward,
                  initial=UniformBox(low, high), controllers=["deterministic", "stochastic-tree"])
    if __name__ == "__main__":          # worker processes re-import the main script
        run_study(study, "out/mine", workers=2)
        write_report("out/mine")

The same study runs from the command line: ``nmpc-compare run path/to/file.py``.
"""

from .definition import ControllerSpec, GaussianInitial, Study, StudyError, UniformBox, run_noise, run_seed_sequence
from .closed_loop import run_closed_loop
from .execution import StudyOutcome, run_study
from .loading import experiment_names, load_experiment
from .store import ResultStore, RunRecord
from .._lazy import lazy_names

#: Imported when first used: the statistics (scipy.stats, about 1.5 s) and the report
#: (matplotlib) are not needed to check a command line, to define a study or in its workers.
_LAZY = {**dict.fromkeys(("ControllerStats", "PairedComparison", "StudyStatistics", "TestResult", "holm",
                          "paired_comparison", "runs_frame", "study_statistics"), "statistics"),
         **dict.fromkeys(("summary_dict", "write_report"), "report")}
__getattr__, __dir__ = lazy_names(__name__, _LAZY, globals())

__all__ = [
    "Study", "ControllerSpec", "UniformBox", "GaussianInitial", "StudyError", "run_noise", "run_seed_sequence",
    "run_study", "run_closed_loop", "StudyOutcome", "load_experiment", "experiment_names",
    "ControllerStats", "PairedComparison", "StudyStatistics", "TestResult", "holm",
    "paired_comparison", "study_statistics", "runs_frame", "ResultStore", "RunRecord", "write_report", "summary_dict",
]
