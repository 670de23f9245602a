"""Localization: the stages that turn (query, reference) pairs into camera poses with an
NFA, and the pairs they read.

* :mod:`.stage`    image localization (``localize --root``): driver; ``main(conf, root, city,
                   split, out) -> LOC.csv``
* :mod:`.conf`     its settings (:class:`ImageLocalizeConf`, nesting the slicing, execution and
                   OSA-CVL confs), output file names, the orientation noise of a query
* :mod:`.worker`   one pair on a worker: images -> slice poses -> journal record
* :mod:`.journal`  LOC.journal.jsonl: records, index, resume
* :mod:`.outputs`  every table and LOC.meta.json, written from the journal
* :mod:`.poses`    OSA-CVL over slice poses (``localize --slice-poses``): ``main(conf,
                   slice_poses, out) -> LOC.csv``; also the LOC.csv writer the image stage uses
* :mod:`.pairs`    the make-pairs stage (``main(root, city, split, out) -> PairsResult``) and the
                   pairs file ``localize --pairs`` reads
"""

from slicecli.localize.conf import ImageLocalizeConf, output_paths, rotation_for
from slicecli.localize.journal import index_journal, read_journal
from slicecli.localize.pairs import Pair, make_pairs, read_pairs
from slicecli.localize.poses import LocalizeConf, localize_poses, sidecar_path
from slicecli.localize.stage import main, run

__all__ = ["ImageLocalizeConf", "LocalizeConf", "Pair", "index_journal", "localize_poses", "main", "make_pairs",
           "output_paths", "read_journal", "read_pairs", "rotation_for", "run", "sidecar_path"]
