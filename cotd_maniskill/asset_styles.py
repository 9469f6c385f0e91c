"""How a prompt's object assets are framed (`cotd_maniskill.prompt`): the env's `prompt_assets`
option, recorded by the demonstrations (`cotd.prompt_assets` in each chunk's JSON) and by a
trained policy's config (`data.prompt_assets`), so that the closed loop renders a policy's
prompts as its training data showed them. Plain Python: configs and the dataset read it without
the simulator.

- "zoomed" (the default): each camera narrows onto the object for the shot (as VIMA-Bench's
  object images), its thinnest side at least `MIN_THIN_PIXELS` wide;
- "scene-scale": the object as the camera sees it in the scene, what demonstrations and runs
  made before the styles existed hold (`LEGACY_PROMPT_ASSETS`).
"""

PROMPT_ASSET_STYLES = ("zoomed", "scene-scale")
DEFAULT_PROMPT_ASSETS = PROMPT_ASSET_STYLES[0]
#: The style of demonstrations and configs that name none (made before styles existed).
LEGACY_PROMPT_ASSETS = "scene-scale"


def check_prompt_assets(style: str) -> str:
    """`style` if it is one of PROMPT_ASSET_STYLES, else a ValueError listing them."""
    if style not in PROMPT_ASSET_STYLES:
        raise ValueError(f"prompt_assets must be one of {list(PROMPT_ASSET_STYLES)}, got {style!r}")
    return style
