"""Message stamps as integer nanoseconds (the key every node matches frames, steps and latents
by). Plain Python: works on any object with ``sec`` and ``nanosec``."""


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
