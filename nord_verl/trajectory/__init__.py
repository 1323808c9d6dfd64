"""k-disc trajectory tokens: the codebook (build / encode / decode / save / load) and token strings.

Importing this package needs only numpy; scipy and tqdm load when a codebook is built or used
for encoding.
"""

from nord_verl.trajectory.box import VehicleBox
from nord_verl.trajectory.codebook import KDiscCodebook
from nord_verl.trajectory.tokens import format_tokens, is_token_string, parse_tokens, token_strings

__all__ = ["KDiscCodebook", "VehicleBox", "format_tokens", "is_token_string", "parse_tokens", "token_strings"]
