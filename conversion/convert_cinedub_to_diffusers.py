#!/usr/bin/env python
"""Convert the released CineDub stable-audio-tools checkpoint into a diffusers folder.

    python conversion/convert_cinedub_to_diffusers.py --checkpoint step=300000.ckpt --model-config model_config.json \
        --output ./cinedub-diffusers --text-encoder google/t5gemma-ml-ml-ul2 --audio-text-encoder google/flan-t5-base

Same as `cinedub convert ...`. Run with --help for every option.
"""

import sys

from cinedub_diffusers.commands.convert import main

if __name__ == "__main__":
    sys.exit(main())
