"""The episode format moved to :mod:`shared.episode` (a contract between curation, recorder and
trainer); this alias keeps ``services.curation.episode_format`` imports working."""

import sys

from shared import episode as _episode

sys.modules[__name__] = _episode
