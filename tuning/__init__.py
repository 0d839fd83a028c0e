"""Gradient-based tuning of the DSAC / DMSAC adaptation gains (Optax).

``tuning.tune(tuning.tune_spec(...), out)`` and ``tuning.write_report`` are what ``fjsac-tune`` runs;
:class:`TuneSpec` is one run, complete.
"""

from .aggregate import Aggregation as Aggregation
from .aggregate import aggregate as aggregate
from .losses import LossTerms as LossTerms
from .losses import LossWeights as LossWeights
from .losses import loss_terms as loss_terms
from .losses import soft_corner_overshoots as soft_corner_overshoots
from .members import Members as Members
from .members import build_members as build_members
from .objective import Objective as Objective
from .objective import make_objective as make_objective
from .optimizer import RunIO as RunIO
from .optimizer import TuneResult as TuneResult
from .optimizer import run_tuning as run_tuning
from .options import TuneOptions as TuneOptions
from .options import tune_spec as tune_spec
from .parametrization import GainParametrization as GainParametrization
from .parametrization import joint_damping_floor as joint_damping_floor
from .parametrization import make_parametrization as make_parametrization
from .run import TuneOutcome as TuneOutcome
from .run import tune as tune
from .run import write_report as write_report
from .spec import Curriculum as Curriculum
from .spec import LossSpec as LossSpec
from .spec import MemberSpec as MemberSpec
from .spec import OptimiserSpec as OptimiserSpec
from .spec import ParamSpec as ParamSpec
from .spec import TaskSpec as TaskSpec
from .spec import TuneSpec as TuneSpec
