#!/usr/bin/env python
"""Convert an open_clip image tower (`open_clip_pytorch_model.bin`, keys `visual.*`) to a transformers folder.

python conversion/convert_clip.py --checkpoint open_clip_pytorch_model.bin --output ./image_encoder
"""

import sys

from cinedub_diffusers.conversion.cli import clip_main

if __name__ == "__main__":
    sys.exit(clip_main())
