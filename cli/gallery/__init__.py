"""``md view``'s gallery: what a folder holds (:mod:`.kinds`), as a page of turntable
thumbnails and a three.js viewer that opens from disk (:mod:`.build`, :mod:`.assets`,
:mod:`.page`), or served on 127.0.0.1 (:mod:`.serve`). The page itself lives in ``viewer/``."""
