"""torsion-jax: structural dynamics of e-bike drive units — model, simulate, compare, fit, diagnose.

float64 is switched on at import (`jax_enable_x64`): every array in the package is double precision.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from .design import bundled_path as bundled_path  # noqa: E402
from .design import load_design as load_design  # noqa: E402
from .errors import InputError as InputError  # noqa: E402
from .modal import Modes as Modes  # noqa: E402
from .modal import damped_modes as damped_modes  # noqa: E402
from .modal import energy_fractions as energy_fractions  # noqa: E402
from .modal import frequencies_hz as frequencies_hz  # noqa: E402
from .modal import modal_summary as modal_summary  # noqa: E402
from .modal import modes as modes  # noqa: E402
from .modal import sensitivity_autodiff as sensitivity_autodiff  # noqa: E402
from .modal import sensitivity_closed_form as sensitivity_closed_form  # noqa: E402
from .model.drive_unit import DOFS as DOFS  # noqa: E402
from .model.drive_unit import ELEMENTS as ELEMENTS  # noqa: E402
from .model.drive_unit import DriveUnit as DriveUnit  # noqa: E402
from .model.drive_unit import damping_matrix as damping_matrix  # noqa: E402
from .model.drive_unit import gear_ratio as gear_ratio  # noqa: E402
from .model.drive_unit import get_param as get_param  # noqa: E402
from .model.drive_unit import load_damping as load_damping  # noqa: E402
from .model.drive_unit import mass_matrix as mass_matrix  # noqa: E402
from .model.drive_unit import model_matrices as model_matrices  # noqa: E402
from .model.drive_unit import param_names as param_names  # noqa: E402
from .model.drive_unit import set_params as set_params  # noqa: E402
from .model.drive_unit import stiffness_matrix as stiffness_matrix  # noqa: E402

__version__ = "0.1.0"
