"""The paper's evaluation protocols (section 7): COCO recognition (Tables 1, 3) and
PartImageNet part localization (Tables 2, 4); ``tables`` renders their reports.

Run them with ``vimex eval coco`` and ``vimex eval partimagenet``.
"""
