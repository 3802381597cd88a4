"""Which speech engines this machine has: for tests that skip, with the reason, when one is missing."""
from __future__ import annotations


def _reason(check) -> str | None:
    from bodyformer.model.errors import UserError

    try:
        check()
    except UserError as e:
        return str(e)
    return None


def espeak_missing() -> str | None:
    """None when espeak-ng's library loads, else the one-sentence reason (naming the package)."""
    from bodyformer.model.corpus.tts import check_espeak
    return _reason(check_espeak)


def piper_missing() -> str | None:
    """None when Piper and its bundled voice load, else the one-sentence reason."""
    from bodyformer.model.corpus.tts import check_piper
    return _reason(check_piper)
