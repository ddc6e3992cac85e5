//! The layout camal sends with a recording: the query, the matched and the correct
//! reference large along the top, the candidate strip under them, then the plots, the
//! similarity matrix, the failures and the end-of-run views. Side panels start
//! collapsed so the views get the window.

use rerun::blueprint::{
    Blueprint, BlueprintActivation, BlueprintPanel, ContainerLike, Horizontal, MapView, SelectionPanel, Spatial2DView,
    Tabs, TextDocumentView, TextLogView, TimePanel, TimeSeriesView, Vertical,
};
use rerun::RecordingStream;

use super::{rr_err, Setup};
use crate::error::Result;

pub fn send(rec: &RecordingStream, s: &Setup) -> Result<()> {
    use rerun::blueprint::components::{PanelState, PlayState};
    let mut images = vec![
        Spatial2DView::new("query · attention").with_origin("query").into(),
        Spatial2DView::new("matched reference").with_origin("match/reference").into(),
    ];
    if s.has_truth {
        images.push(Spatial2DView::new("correct reference").with_origin("match/truth").into());
    }
    let strip = Spatial2DView::new("top candidates (green: right, red: wrong)").with_origin("match/candidates");

    let mut plots = vec![TimeSeriesView::new("scores")
        .with_contents(["+ match/score", "+ match/runner_up", "+ match/margin", "+ match/wrong"])
        .into()];
    if s.has_truth {
        plots.push(TimeSeriesView::new("correct (1) / wrong (0)").with_contents(["+ match/correct"]).into());
    }
    plots.push(
        TimeSeriesView::new("reference index: matched vs correct")
            .with_contents(["+ match/reference_index", "+ match/truth_index", "+ match/image_reference_index"])
            .into(),
    );
    let shares: Vec<f32> = if s.has_truth { vec![0.4, 0.2, 0.4] } else { vec![0.55, 0.45] };
    let plots = Vertical::new(plots).with_row_shares(shares);

    let similarity: ContainerLike =
        Spatial2DView::new("similarity (red: matched, white: correct)").with_origin("eval/similarity").into();
    // With positions, the map comes first: where the drive went and where it was wrong.
    let middle: ContainerLike = match s.route.first().map(|p| p.geo.is_some()) {
        None => similarity,
        Some(geodetic) => {
            let title = "map (blue: route, yellow: query track, green/red: answers, red lines: errors)";
            let map: ContainerLike = if geodetic {
                MapView::new(title).with_origin("geo").into()
            } else {
                Spatial2DView::new(title).with_origin("map").into()
            };
            Tabs::new([map, similarity]).into()
        }
    };
    let review = Tabs::new([
        TextLogView::new("failures").with_origin("eval/failures").into(),
        TextDocumentView::new("summary").with_origin("eval/summary").into(),
    ]);
    let end = Tabs::new([
        Spatial2DView::new("precision-recall").with_origin("eval/pr_curve").into(),
        TimeSeriesView::new("stage times (ms)").with_contents(["+ timing/**", "- timing/queued"]).into(),
        TimeSeriesView::new("queued in the pipeline (ms)").with_contents(["+ timing/queued"]).into(),
        TimeSeriesView::new("sequence confidence").with_contents(["+ match/confidence"]).into(),
        TimeSeriesView::new("error (m)").with_contents(["+ eval/error_m"]).into(),
    ]);
    let side = Vertical::new([review.into(), end.into()]).with_row_shares([0.42, 0.58]);
    let bottom = Horizontal::new([plots.into(), middle, side.into()]).with_column_shares([1.3, 1.0, 1.0]);
    let root =
        Vertical::new([Horizontal::new(images).into(), strip.into(), bottom.into()]).with_row_shares([0.38, 0.12, 0.5]);

    let time = TimePanel::new()
        .with_timeline("frame")
        .with_state(PanelState::Collapsed)
        // A saved drive opens on its last frame (the whole matrix, every failure
        // listed); a live one follows the newest frame too.
        .with_play_state(if s.live { PlayState::Following } else { PlayState::Paused })
        .with_fps(10.0);
    Blueprint::new(root)
        .with_auto_views(false)
        .with_blueprint_panel(BlueprintPanel::from_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::from_state(PanelState::Collapsed))
        .with_time_panel(time)
        .send(rec, BlueprintActivation::default())
        .map_err(rr_err)
}
