"""fjsac_jax: differentiable simulator of a flexible-joint space arm under simple adaptive control."""

from importlib.metadata import PackageNotFoundError, version

from .config import SimConfig as SimConfig
from .controller import Controller as Controller
from .controller import ControllerState as ControllerState
from .controller import Measurement as Measurement
from .controller import make_controller as make_controller
from .devices import use_cpu_cores as use_cpu_cores
from .dynamics import coriolis_matrix as coriolis_matrix
from .dynamics import forward_kinematics as forward_kinematics
from .dynamics import inverse_kinematics as inverse_kinematics
from .dynamics import jacobian as jacobian
from .dynamics import mass_matrix as mass_matrix
from .dynamics import plant_derivative as plant_derivative
from .dynamics import rk4_step as rk4_step
from .dynamics import total_energy as total_energy
from .gains import CONTROLLERS as CONTROLLERS
from .gains import Gains as Gains
from .gains import gains_from_dict as gains_from_dict
from .gains import gains_to_dict as gains_to_dict
from .gains import load_gains as load_gains
from .gains import paper_gains as paper_gains
from .gains import save_gains as save_gains
from .gains import validate_gains as validate_gains
from .loop import LoopSettings as LoopSettings
from .loop import LoopSpec as LoopSpec
from .loop import ideal_loop as ideal_loop
from .loop import loop_draws as loop_draws
from .loop import loop_settings as loop_settings
from .metrics import Metrics as Metrics
from .metrics import MetricStats as MetricStats
from .metrics import adaptive_gain_norm_per_lap as adaptive_gain_norm_per_lap
from .metrics import compute_metrics as compute_metrics
from .metrics import corner_overshoots as corner_overshoots
from .metrics import metrics_to_dict as metrics_to_dict
from .metrics import model_following_error as model_following_error
from .metrics import path_error as path_error
from .metrics import peak_deflection as peak_deflection
from .metrics import residual_oscillation as residual_oscillation
from .metrics import torque_stats as torque_stats
from .params import PLANT_DEFAULTS as PLANT_DEFAULTS
from .params import PlantParams as PlantParams
from .params import default_plant as default_plant
from .params import load_plant as load_plant
from .params import plant_batch as plant_batch
from .params import plant_from_dict as plant_from_dict
from .params import plant_to_dict as plant_to_dict
from .params import save_plant as save_plant
from .params import stack_plants as stack_plants
from .params import validate_plant as validate_plant
from .paths import check_reach as check_reach
from .paths import circle_path as circle_path
from .paths import load_path_csv as load_path_csv
from .paths import path_from_option as path_from_option
from .reference_model import ReferenceModel as ReferenceModel
from .scenario import Scenario as Scenario
from .scenario import concat_scenarios as concat_scenarios
from .scenario import member_path as member_path
from .scenario import scenario_grid as scenario_grid
from .scenario import scenario_size as scenario_size
from .scenario import take_members as take_members
from .scenario import with_loop as with_loop
from .simulate import Rollout as Rollout
from .simulate import simulate as simulate
from .simulate import simulate_batch as simulate_batch
from .stability import check_step_size as check_step_size
from .sweep import SweepHooks as SweepHooks
from .sweep import SweepResult as SweepResult
from .sweep import device_mesh as device_mesh
from .sweep import sweep as sweep
from .trajectory import Trajectory as Trajectory
from .trajectory import circle_trajectory as circle_trajectory
from .trajectory import pad_trajectory as pad_trajectory
from .trajectory import polyline_trajectory as polyline_trajectory
from .trajectory import repeat_trajectory as repeat_trajectory
from .trajectory import reverse_trajectory as reverse_trajectory
from .trajectory import square_trajectory as square_trajectory
from .trajectory import stack_trajectories as stack_trajectories

try:
    __version__ = version("fjsac-jax")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0"
