//! Vocabulary of the synthetic world: room types (with their Matterport3D region codes and
//! the words people use for them), named colours, wall patterns, floor materials and object
//! kinds (with their mpcat40 category). The furnisher decides what exists, the renderer
//! draws it with these colours, and the describer names it with these words, so every word
//! in a description names something that was drawn.

/// Linear-ish RGB in 0..1 (written to JPEG as-is, no gamma step).
pub type Rgb = [f32; 3];

/// Room types used by the generator. Codes are the Matterport3D region labels (formats.md §3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum RoomType {
    Bathroom,
    Bedroom,
    Closet,
    Dining,
    Entryway,
    Family,
    Hallway,
    Library,
    Laundry,
    Kitchen,
    Living,
    Lounge,
    Office,
    Rec,
    Stairs,
    Toilet,
    Tv,
    Gym,
}

impl RoomType {
    /// The one-character Matterport region label code.
    pub fn code(self) -> char {
        match self {
            RoomType::Bathroom => 'a',
            RoomType::Bedroom => 'b',
            RoomType::Closet => 'c',
            RoomType::Dining => 'd',
            RoomType::Entryway => 'e',
            RoomType::Family => 'f',
            RoomType::Hallway => 'h',
            RoomType::Library => 'i',
            RoomType::Laundry => 'j',
            RoomType::Kitchen => 'k',
            RoomType::Living => 'l',
            RoomType::Lounge => 'n',
            RoomType::Office => 'o',
            RoomType::Rec => 'r',
            RoomType::Stairs => 's',
            RoomType::Toilet => 't',
            RoomType::Tv => 'v',
            RoomType::Gym => 'w',
        }
    }

    /// Words for the room, the first being the plain one. All are safe with "a"/"the".
    pub fn names(self) -> &'static [&'static str] {
        match self {
            RoomType::Bathroom => &["bathroom", "bathroom", "washroom"],
            RoomType::Bedroom => &["bedroom"],
            RoomType::Closet => &["closet", "walk-in closet", "dressing room"],
            RoomType::Dining => &["dining room", "dining area"],
            RoomType::Entryway => &["entryway", "foyer", "entrance hall"],
            RoomType::Family => &["family room", "den"],
            RoomType::Hallway => &["hallway", "corridor", "hall"],
            RoomType::Library => &["library", "reading room"],
            RoomType::Laundry => &["laundry room", "laundry", "utility room"],
            RoomType::Kitchen => &["kitchen"],
            RoomType::Living => &["living room", "sitting room"],
            RoomType::Lounge => &["lounge"],
            RoomType::Office => &["office", "study", "home office"],
            RoomType::Rec => &["game room", "rec room", "games room"],
            RoomType::Stairs => &["stairwell", "staircase"],
            RoomType::Toilet => &["toilet", "powder room", "half bath"],
            RoomType::Tv => &["TV room", "media room"],
            RoomType::Gym => &["gym", "home gym", "exercise room"],
        }
    }
}

/// Named colours. Every colour used for a surface that a description may mention is one of
/// these, so the colour word in the text is the colour in the image.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Colour {
    White,
    Cream,
    Beige,
    LightGrey,
    Grey,
    DarkGrey,
    Black,
    Red,
    Maroon,
    Orange,
    Yellow,
    Green,
    DarkGreen,
    Olive,
    Teal,
    LightBlue,
    Blue,
    Navy,
    Purple,
    Pink,
    Brown,
    DarkBrown,
    Tan,
    Silver,
    Terracotta,
    Gold,
}

impl Colour {
    pub fn name(self) -> &'static str {
        match self {
            Colour::White => "white",
            Colour::Cream => "cream",
            Colour::Beige => "beige",
            Colour::LightGrey => "light grey",
            Colour::Grey => "grey",
            Colour::DarkGrey => "dark grey",
            Colour::Black => "black",
            Colour::Red => "red",
            Colour::Maroon => "maroon",
            Colour::Orange => "orange",
            Colour::Yellow => "yellow",
            Colour::Green => "green",
            Colour::DarkGreen => "dark green",
            Colour::Olive => "olive",
            Colour::Teal => "teal",
            Colour::LightBlue => "light blue",
            Colour::Blue => "blue",
            Colour::Navy => "navy",
            Colour::Purple => "purple",
            Colour::Pink => "pink",
            Colour::Brown => "brown",
            Colour::DarkBrown => "dark brown",
            Colour::Tan => "tan",
            Colour::Silver => "silver",
            Colour::Terracotta => "terracotta",
            Colour::Gold => "gold",
        }
    }

    pub fn rgb(self) -> Rgb {
        match self {
            Colour::White => [0.93, 0.93, 0.91],
            Colour::Cream => [0.96, 0.90, 0.74],
            Colour::Beige => [0.84, 0.76, 0.60],
            Colour::LightGrey => [0.76, 0.77, 0.78],
            Colour::Grey => [0.52, 0.53, 0.54],
            Colour::DarkGrey => [0.27, 0.28, 0.30],
            Colour::Black => [0.07, 0.07, 0.08],
            Colour::Red => [0.80, 0.14, 0.12],
            Colour::Maroon => [0.46, 0.09, 0.13],
            Colour::Orange => [0.95, 0.52, 0.13],
            Colour::Yellow => [0.97, 0.86, 0.22],
            Colour::Green => [0.28, 0.66, 0.28],
            Colour::DarkGreen => [0.10, 0.36, 0.16],
            Colour::Olive => [0.50, 0.50, 0.18],
            Colour::Teal => [0.07, 0.54, 0.54],
            Colour::LightBlue => [0.60, 0.78, 0.94],
            Colour::Blue => [0.16, 0.32, 0.82],
            Colour::Navy => [0.09, 0.13, 0.40],
            Colour::Purple => [0.50, 0.24, 0.62],
            Colour::Pink => [0.96, 0.58, 0.70],
            Colour::Brown => [0.47, 0.30, 0.16],
            Colour::DarkBrown => [0.27, 0.16, 0.09],
            Colour::Tan => [0.78, 0.62, 0.42],
            Colour::Silver => [0.74, 0.76, 0.79],
            Colour::Terracotta => [0.75, 0.38, 0.24],
            Colour::Gold => [0.83, 0.66, 0.22],
        }
    }

    /// Rough perceptual distance (for picking colours that read as different).
    pub fn distance(self, o: Colour) -> f32 {
        let a = self.rgb();
        let b = o.rgb();
        let d = [
            (a[0] - b[0]) * 0.9,
            (a[1] - b[1]) * 1.2,
            (a[2] - b[2]) * 0.8,
        ];
        (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
    }
}

/// Colours walls are painted in.
pub const WALL_COLOURS: &[Colour] = &[
    Colour::White,
    Colour::Cream,
    Colour::Beige,
    Colour::LightGrey,
    Colour::Grey,
    Colour::Red,
    Colour::Maroon,
    Colour::Orange,
    Colour::Yellow,
    Colour::Green,
    Colour::Olive,
    Colour::Teal,
    Colour::LightBlue,
    Colour::Blue,
    Colour::Navy,
    Colour::Purple,
    Colour::Pink,
    Colour::Tan,
];

/// Second colours of wall patterns.
pub const PATTERN_COLOURS: &[Colour] = &[
    Colour::White,
    Colour::Cream,
    Colour::Black,
    Colour::DarkGrey,
    Colour::Red,
    Colour::Yellow,
    Colour::Green,
    Colour::Blue,
    Colour::Navy,
    Colour::Brown,
    Colour::Gold,
    Colour::Pink,
    Colour::Orange,
];

/// Colours of soft furnishings (sofas, blankets, rugs, armchairs, exercise balls).
pub const FABRIC_COLOURS: &[Colour] = &[
    Colour::Red,
    Colour::Blue,
    Colour::Green,
    Colour::Yellow,
    Colour::Grey,
    Colour::Beige,
    Colour::Brown,
    Colour::Navy,
    Colour::Purple,
    Colour::Orange,
    Colour::Teal,
    Colour::Pink,
    Colour::Black,
    Colour::White,
];

/// Wall decoration patterns, drawn in wall coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum WallPattern {
    Plain,
    Stripes,
    Checks,
    Dots,
    Diamonds,
    Wainscot,
    Brick,
}

/// All patterns, plain listed twice so that plain walls are the most common, as in houses.
pub const WALL_PATTERNS: &[WallPattern] = &[
    WallPattern::Plain,
    WallPattern::Plain,
    WallPattern::Stripes,
    WallPattern::Checks,
    WallPattern::Dots,
    WallPattern::Diamonds,
    WallPattern::Wainscot,
    WallPattern::Brick,
];

/// Floor materials.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum FloorKind {
    Wood,
    Tiles,
    Carpet,
    Checker,
}

/// Object kinds. Shapes are built in `shapes.rs`; names and categories are here.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ObjectKind {
    Bed,
    Nightstand,
    Wardrobe,
    Dresser,
    Toilet,
    Sink,
    Bathtub,
    Mirror,
    Picture,
    Window,
    Clock,
    Whiteboard,
    Sofa,
    Armchair,
    CoffeeTable,
    Table,
    Chair,
    Tv,
    Plant,
    Bookshelf,
    Desk,
    Computer,
    Counter,
    Stove,
    Fridge,
    WashingMachine,
    Fireplace,
    Rug,
    FloorLamp,
    Piano,
    Treadmill,
    ExerciseBall,
    PoolTable,
    Bench,
    CoatRack,
    ClothesRail,
    Shelves,
    Stairs,
}

impl ObjectKind {
    /// Singular noun phrases (first is the plain one), used with "a"/"an".
    pub fn names(self) -> &'static [&'static str] {
        use ObjectKind::*;
        match self {
            Bed => &["bed"],
            Nightstand => &["nightstand", "bedside table"],
            Wardrobe => &["wardrobe", "tall wooden wardrobe"],
            Dresser => &["dresser", "chest of drawers"],
            Toilet => &["toilet"],
            Sink => &["sink", "washbasin"],
            Bathtub => &["bathtub", "bath tub", "tub"],
            Mirror => &["mirror"],
            Picture => &[
                "framed picture",
                "painting",
                "picture on the wall",
                "framed print",
            ],
            Window => &["window"],
            Clock => &["clock", "wall clock"],
            Whiteboard => &["whiteboard"],
            Sofa => &["sofa", "couch"],
            Armchair => &["armchair"],
            CoffeeTable => &["coffee table"],
            Table => &["table", "dining table"],
            Chair => &["chair"],
            Tv => &["TV", "television", "flat screen TV"],
            Plant => &["plant", "potted plant", "houseplant"],
            Bookshelf => &["bookshelf", "bookcase", "shelf full of books"],
            Desk => &["desk"],
            Computer => &["computer", "computer monitor"],
            Counter => &["kitchen counter", "counter", "row of cabinets"],
            Stove => &["stove", "oven", "cooker"],
            Fridge => &["fridge", "refrigerator"],
            WashingMachine => &["washing machine", "washer"],
            Fireplace => &["fireplace"],
            Rug => &["rug"],
            FloorLamp => &["floor lamp", "standing lamp"],
            Piano => &["piano"],
            Treadmill => &["treadmill"],
            ExerciseBall => &["exercise ball", "yoga ball"],
            PoolTable => &["pool table"],
            Bench => &["bench"],
            CoatRack => &["coat rack"],
            ClothesRail => &["rail of clothes", "clothes rack"],
            Shelves => &["shelving unit", "set of shelves"],
            Stairs => &["staircase", "flight of stairs"],
        }
    }

    /// Plural of the plain name.
    pub fn plural(self) -> &'static str {
        use ObjectKind::*;
        match self {
            Bed => "beds",
            Nightstand => "nightstands",
            Wardrobe => "wardrobes",
            Dresser => "dressers",
            Toilet => "toilets",
            Sink => "sinks",
            Bathtub => "bathtubs",
            Mirror => "mirrors",
            Picture => "framed pictures",
            Window => "windows",
            Clock => "clocks",
            Whiteboard => "whiteboards",
            Sofa => "sofas",
            Armchair => "armchairs",
            CoffeeTable => "coffee tables",
            Table => "tables",
            Chair => "chairs",
            Tv => "TVs",
            Plant => "plants",
            Bookshelf => "bookshelves",
            Desk => "desks",
            Computer => "computers",
            Counter => "kitchen counters",
            Stove => "stoves",
            Fridge => "fridges",
            WashingMachine => "washing machines",
            Fireplace => "fireplaces",
            Rug => "rugs",
            FloorLamp => "floor lamps",
            Piano => "pianos",
            Treadmill => "treadmills",
            ExerciseBall => "exercise balls",
            PoolTable => "pool tables",
            Bench => "benches",
            CoatRack => "coat racks",
            ClothesRail => "clothes racks",
            Shelves => "shelving units",
            Stairs => "staircases",
        }
    }

    /// Plain name.
    pub fn name(self) -> &'static str {
        self.names()[0]
    }

    /// Whether the object hangs on a wall (drawn as a wall decal).
    pub fn on_wall(self) -> bool {
        matches!(
            self,
            ObjectKind::Mirror
                | ObjectKind::Picture
                | ObjectKind::Window
                | ObjectKind::Clock
                | ObjectKind::Whiteboard
        )
    }

    /// Matterport mpcat40 category (index, name) for the `.house` C records.
    pub fn mpcat40(self) -> (u32, &'static str) {
        use ObjectKind::*;
        match self {
            Bed => (11, "bed"),
            Nightstand | Dresser => (13, "chest_of_drawers"),
            Wardrobe | Counter => (7, "cabinet"),
            Toilet => (18, "toilet"),
            Sink => (15, "sink"),
            Bathtub => (25, "bathtub"),
            Mirror => (21, "mirror"),
            Picture => (6, "picture"),
            Window => (9, "window"),
            Clock | Computer => (39, "objects"),
            Whiteboard => (35, "board_panel"),
            Sofa => (10, "sofa"),
            Armchair | Chair => (3, "chair"),
            CoffeeTable | Table | Desk | PoolTable => (5, "table"),
            Tv => (22, "tv_monitor"),
            Plant => (14, "plant"),
            Bookshelf | Shelves => (31, "shelving"),
            Stove | Fridge | WashingMachine => (37, "appliances"),
            Fireplace => (27, "fireplace"),
            Rug => (2, "floor"),
            FloorLamp => (28, "lighting"),
            Piano | CoatRack => (36, "furniture"),
            Treadmill | ExerciseBall => (33, "gym_equipment"),
            Bench => (34, "seating"),
            ClothesRail => (38, "clothes"),
            Stairs => (16, "stairs"),
        }
    }

    /// Whether a description may name the object's main colour ("a red sofa").
    pub fn colour_worth_saying(self) -> bool {
        matches!(
            self,
            ObjectKind::Sofa
                | ObjectKind::Armchair
                | ObjectKind::Bed
                | ObjectKind::Rug
                | ObjectKind::ExerciseBall
                | ObjectKind::Fridge
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wall_and_pattern_palettes_have_distinct_pairs() {
        // Every wall colour has at least a few pattern colours that read as different.
        for &w in WALL_COLOURS {
            let n = PATTERN_COLOURS
                .iter()
                .filter(|&&p| p.distance(w) > 0.35)
                .count();
            assert!(n >= 4, "{w:?}");
        }
    }
}
