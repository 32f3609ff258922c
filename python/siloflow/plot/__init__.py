"""Figures people would rather look at than read. Every figure has labelled axes with units,
error bars where the error is known, and a legend.

==================  ==============================================================
module              draws
==================  ==============================================================
``style``           the shared style: pyplot on Agg, ``errorbar``, ``finish``, ``save``
``particles``       mixing pictures, runs side by side, overlap close-ups
``analyses``        each analysis's figure (``draw_*`` on an Axes, ``*_figure`` saved)
``run``             the figures of one finished run (``run_figures``)
``chapter``         the thesis chapter's figures 2-2 to 2-10
==================  ==============================================================
"""

#: The chapter's figures that ``siloflow figures`` redraws (here, so the command line can list
#: them without importing matplotlib).
CHAPTER = ("fig2-2", "fig2-4", "fig2-6", "fig2-7", "fig2-8", "fig2-9", "fig2-10")
