"""The web app as a Hugging Face Space starts it (`python app.py`): the same page as `cinedub app`.

The model, device and dtype come from CINEDUB_MODEL (default: the bundled synth-tiny), CINEDUB_DEVICE and
CINEDUB_DTYPE; the address and port from Gradio's own GRADIO_SERVER_NAME / GRADIO_SERVER_PORT (a Space sets them).
The Space installs `cinedub-diffusers[app]` (its requirements.txt).
"""

import os

from cinedub_diffusers.app import build_app, launch

demo = build_app(
    os.environ.get("CINEDUB_MODEL", "synth-tiny"),
    device=os.environ.get("CINEDUB_DEVICE", "cpu"),
    dtype=os.environ.get("CINEDUB_DTYPE", "float32"),
    concurrency=int(os.environ.get("CINEDUB_CONCURRENCY", "1")),
)

if __name__ == "__main__":
    launch(demo, host=None, port=None)
