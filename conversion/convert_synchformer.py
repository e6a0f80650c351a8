#!/usr/bin/env python
"""Convert MMAudio's `synchformer_state_dict.pth` into a `SynchformerVisionModel` folder.

python conversion/convert_synchformer.py --checkpoint synchformer_state_dict.pth --output ./video_encoder
"""

import sys

from cinedub_diffusers.conversion.cli import synchformer_main

if __name__ == "__main__":
    sys.exit(synchformer_main())
