"""Runtime subspace dynamics with the learned contact field (method.md Sec. 4).

    from contact_deform.dynamics import Simulator, SimConfig, StepResult, ContactInfo
"""
from .contact import ContactInfo, RadialField
from .settings import SimConfig
from .simulator import Simulator, StepResult, load_fields

__all__ = ["Simulator", "SimConfig", "StepResult", "ContactInfo", "RadialField", "load_fields"]
