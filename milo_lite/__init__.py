"""milo_lite: the library behind the MILO book (Chang et al., NeurIPS 2021)."""
from .presets import PRESETS, get_preset
from .utils import seed_everything

__version__ = "0.1.0"
__all__ = ["PRESETS", "get_preset", "seed_everything", "__version__"]
