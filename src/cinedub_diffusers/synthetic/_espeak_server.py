"""A small libespeak-ng server, run as a script (`python .../_espeak_server.py`) by `speech.Espeak`.

It initialises the library once and then, for each request on stdin, forks a child that synthesises from that
pristine state and exits. libespeak-ng carries state from one utterance to the next (random pitch jitter, among
others), so this is what makes each utterance depend on its own request alone. The server imports only the standard
library and runs no threads, so forking it is safe (forking a process that runs threads, as PyAV and pool workers
do, can deadlock the child).

Set `CINEDUB_ESPEAK_LIBRARY` to the library's path when it is not where the system looks.

Protocol: 4-byte big-endian length + pickle, both ways. Request: (text, voice, rate, pitch). Reply:
(error message or None, 16-bit mono samples as bytes, events [(type, text_position, length, sample, name)]).
The first reply, sent unasked, is (error or None, native sample rate, []).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import pickle
import struct
import sys

_EVENT_END_OF_LIST, _EVENT_PHONEME = 0, 7
_RATE, _PITCH, _RANGE = 1, 3, 4
_AUDIO_OUTPUT_SYNCHRONOUS, _INITIALIZE_PHONEME_EVENTS = 2, 0x0001
_POS_CHARACTER, _CHARS_UTF8 = 1, 1


class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [
        ("type", ctypes.c_int),
        ("unique_identifier", ctypes.c_uint),
        ("text_position", ctypes.c_int),
        ("length", ctypes.c_int),
        ("audio_position", ctypes.c_int),
        ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p),
        ("id", _EventId),
    ]


_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))


def send(stream, obj) -> None:
    data = pickle.dumps(obj)
    stream.write(struct.pack(">I", len(data)) + data)
    stream.flush()


def receive(stream):
    header = stream.read(4)
    if len(header) < 4:
        return None
    (size,) = struct.unpack(">I", header)
    return pickle.loads(stream.read(size))


class _Library:
    def __init__(self):
        path = os.environ.get("CINEDUB_ESPEAK_LIBRARY") or ctypes.util.find_library("espeak-ng") or "libespeak-ng.so.1"
        self.lib = ctypes.CDLL(path)  # OSError when missing
        self.lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        self.lib.espeak_Synth.argtypes = [
            ctypes.c_char_p,
            ctypes.c_size_t,
            ctypes.c_uint,
            ctypes.c_int,
            ctypes.c_uint,
            ctypes.c_uint,
            ctypes.c_void_p,
            ctypes.c_void_p,
        ]
        self.rate = self.lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, None, _INITIALIZE_PHONEME_EVENTS)
        self.chunks: list[bytes] = []
        self.events: list[tuple] = []
        self.callback = _CALLBACK(self._on_synth)
        self.lib.espeak_SetSynthCallback(self.callback)

    def _on_synth(self, wav, num_samples, events) -> int:
        if num_samples > 0:
            self.chunks.append(ctypes.string_at(wav, num_samples * 2))
        i = 0
        while events[i].type != _EVENT_END_OF_LIST:
            e = events[i]
            name = bytes(e.id.string).split(b"\0")[0].decode() if e.type == _EVENT_PHONEME else ""
            self.events.append((e.type, e.text_position, e.length, e.sample, name))
            i += 1
        return 0

    def synthesize(self, text: str, voice: str, rate: int, pitch: int):
        if self.lib.espeak_SetVoiceByName(voice.encode()) != 0:
            return (f"unknown voice {voice!r}", b"", [])
        self.lib.espeak_SetParameter(_RATE, int(rate), 0)
        self.lib.espeak_SetParameter(_PITCH, int(pitch), 0)
        self.lib.espeak_SetParameter(_RANGE, 50, 0)
        data = text.encode("utf-8")
        if self.lib.espeak_Synth(data, len(data) + 1, 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None) != 0:
            return (f"espeak-ng could not synthesise {text!r}", b"", [])
        self.lib.espeak_Synchronize()
        return (None, b"".join(self.chunks), self.events)


def _forked(library: _Library, request) -> tuple:
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read_fd)
        with os.fdopen(write_fd, "wb") as pipe:
            send(pipe, library.synthesize(*request))
        os._exit(0)
    os.close(write_fd)
    with os.fdopen(read_fd, "rb") as pipe:
        reply = receive(pipe)
    os.waitpid(pid, 0)
    return reply if reply is not None else ("espeak-ng crashed", b"", [])


def main() -> None:
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    try:
        library = _Library()
    except OSError:
        send(stdout, ("libespeak-ng is not installed", 0, []))
        return
    if library.rate <= 0:
        send(stdout, ("libespeak-ng failed to initialise (its data files are missing?)", 0, []))
        return
    send(stdout, (None, library.rate, []))
    while (request := receive(stdin)) is not None:
        send(stdout, _forked(library, request))


if __name__ == "__main__":
    main()
