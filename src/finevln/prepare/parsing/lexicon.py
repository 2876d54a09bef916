"""Word lists of the rule-based landmark parser (``rules.py``) and the phrase normalisation
shared by the parser evaluation and the simulator detector's name matching.

The lists are hand-made for indoor route instructions (R2R / RxR style) and for the objects
of the embedded MiniWorld benchmark; extend them here, never by special-casing sentences.
"""

from __future__ import annotations

import re

# Nouns that can head a landmark phrase (singular forms; plurals are found by ``singular``).
HEAD_NOUNS = frozenset(
    """
    door doorway doorframe entrance entry entryway exit archway arch opening gate threshold
    hall hallway corridor passage passageway walkway foyer lobby landing balcony platform
    stairs stair staircase stairway stairwell step escalator elevator ramp railing rail banister
    bannister handrail
    room bedroom bathroom kitchen kitchenette closet office study den library garage basement
    attic pantry porch patio deck veranda terrace yard garden lawn pool jacuzzi hottub spa gym
    sauna theater theatre lounge nursery laundry
    area space corner wall floor ceiling divider division partition screen curtain column pillar
    post beam fireplace mantel mantle chimney
    table desk chair armchair stool bench couch sofa loveseat sectional ottoman recliner seat
    bed bunk crib cot dresser nightstand wardrobe cabinet cupboard shelf bookshelf bookcase
    shelving rack counter countertop island bar sink toilet tub bathtub shower stall vanity
    mirror towel hamper basket bin trash
    fridge refrigerator freezer stove oven microwave dishwasher washer dryer machine
    tv television monitor screen computer speaker piano organ guitar drum clock lamp light
    chandelier fan vent sconce switch outlet thermostat window skylight blind shutter
    rug carpet mat doormat runner tile
    picture painting photo photograph portrait poster artwork art print frame sculpture statue
    figure bust vase pot plant flower tree bush planter fountain aquarium globe sign
    pew pulpit altar font pond cross crucifix
    suitcase luggage box crate chest trunk barrel bucket bag ball key keycard cone duck duckie
    kit medkit potion bottle cup lantern candle pillow cushion blanket quilt bedspread
    case locker lockers washbasin urinal treadmill bike bicycle unicycle equipment furniture item
    table tables hammock swing grill umbrella car
    wine cellar item object background grain line intersection junction
    """.split()
)

# Heads dropped unless a distinctive modifier comes with them ("dining room", "purple wall"),
# and heads never kept (too large or too vague to box).
GENERIC_HEADS = frozenset("room area space wall floor ceiling corner".split())
NEVER_HEADS = frozenset(
    """
    house building home way side place thing part level direction one bit distance degree
    degrees while time moment turn view sight point feet foot meter meters metre metres yard
    yards inch inches left right middle rest lot couple
    """.split()
)

# Modifiers removed from every phrase: order, direction and quantity words.
DROPPED_MODIFIERS = frozenset(
    """
    first second third fourth fifth sixth last next other another same adjacent opposite
    left right far near nearest closest furthest farthest very main
    one two three four five six seven eight nine ten few several both all some any each every
    """.split()
)

# Modifiers that are kept but do not make a generic head distinctive ("the open area").
GENERIC_MODIFIERS = DROPPED_MODIFIERS | frozenset("small big large little empty open new old whole entire".split())

# Known adjectives and noun modifiers that may start a phrase without a determiner.
MODIFIERS = frozenset(
    """
    red green blue yellow purple grey gray white black brown orange pink beige tan gold golden
    silver dark light colorful colourful striped floral patterned zebra
    wooden wood glass metal metallic marble stone brick tiled tile carpeted leather wicker
    plastic concrete iron steel velvet fabric
    round oval circular square rectangular triangular arched curved spiral sunken covered
    framed carved dividing sliding double french front back glass open closed tall short long
    wide narrow small large big little huge tiny
    dining living sitting family guest master utility laundry exercise workout fitness massage
    hotel office home coffee end exit ping pong pool patio kitchen bathroom bedroom ceiling wine
    shower study entertainment outdoor indoor rocking swinging first-aid traffic rubber pine
    """.split()
)

# Words that end a phrase: prepositions, conjunctions, pronouns, and route verbs.
BREAK_WORDS = frozenset(
    """
    to into through thru past passed by near at in on of with from towards toward onto off out
    up down around across along behind between beside besides before after until till under
    over inside outside beyond above below via against facing within without alongside upon
    and or but then so while once when where which who whose that if as than
    you your it its they them their there here he she we i me my our us
    walk walking go going turn turning exit exiting enter entering stop stopping wait waiting
    take taking head heading continue continuing pass passing make making keep keeping leave
    leaving follow following proceed proceeding move moving climb climbing descend descending
    cross crossing stand standing reach reaching face look looking see veer veering step
    stepping travel traveling get getting come coming is are be being been was were will
    should need can could would have has had do does done use using reached entered
    straight ahead slightly slight forward forwards back backwards around away again just
    halfway all way immediately directly sharp hard quickly right left
    """.split()
)

# Words that are nouns only inside a phrase ("the exit", "the step"), verbs at a clause start.
AMBIGUOUS = frozenset("exit step entrance light bar stand landing opening head end back front cross".split())

# Part words: "the top of the stairs" is about the stairs, "the end table" is a table.
PART_WORDS = frozenset(
    "top bottom end side middle center centre edge base foot head front back rear half corner "
    "set flight pair couple row group bunch series".split()
)

DETERMINERS = frozenset("the a an this that these those your its their some any each every".split())

_TOKEN = re.compile(r"[a-z0-9]+(?:[-'][a-z0-9]+)*|[^\sa-z0-9]")


def tokenize(text: str) -> list[str]:
    """Lower-case word and punctuation tokens; "'s" possessives are split off."""
    tokens = []
    for tok in _TOKEN.findall(text.lower().replace("\u2019", "'")):
        if tok.endswith("'s") and len(tok) > 2:
            tokens.extend([tok[:-2], "'s"])
        else:
            tokens.append(tok)
    return tokens


_IRREGULAR = {"shelves": "shelf", "stairs": "stairs", "glasses": "glass", "people": "person", "series": "series"}


def singular(word: str) -> str:
    """A crude English singular, enough for landmark nouns ("benches" -> "bench")."""
    if word in _IRREGULAR:
        return _IRREGULAR[word]
    if word.endswith("shelves"):
        return word[:-3] + "f"
    if len(word) > 4 and word.endswith("ies"):
        return word[:-3] + "y"
    if len(word) > 4 and word.endswith(("ches", "shes", "sses", "xes")):
        return word[:-2]
    if len(word) > 3 and word.endswith("s") and not word.endswith(("ss", "us", "is")):
        return word[:-1]
    return word


def is_head(word: str) -> bool:
    return word in HEAD_NOUNS or singular(word) in HEAD_NOUNS


def normalize_phrase(phrase: str) -> str:
    """Lower case, punctuation and determiners removed, head noun singular: the form used to
    compare phrases ("The Red Boxes" -> "red box", "a first-aid kit" -> "first-aid kit")."""
    words = [w for w in tokenize(phrase) if re.match(r"[a-z0-9]", w) and w not in DETERMINERS and w != "'s"]
    if not words:
        return ""
    words[-1] = singular(words[-1])
    if words[-1] == "stairs":
        words[-1] = "stair"
    return " ".join(words)


def head_noun(phrase: str) -> str:
    """The singular head noun (last word) of a phrase: "dining room table" -> "table"."""
    norm = normalize_phrase(phrase)
    return norm.rsplit(" ", 1)[-1] if norm else ""
