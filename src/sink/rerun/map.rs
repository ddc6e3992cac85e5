//! The map of a run with positions: the reference route, the query's true track, every
//! answer coloured by correctness and, for each wrong one, a thin line from the truth to
//! it. Geodetic positions go to `geo/*` (a Rerun map view: `GeoPoints`,
//! `GeoLineStrings`, readable on the blank background of an offline machine, which has
//! no tiles); local metres to `map/*` (a 2D view, north up).
//!
//! The answers so far are logged as one entity, again every `every` queries and at the
//! end, so the view shows the whole drive at any frame without one entity per query.

use rerun::{Color, RecordingStream};

use super::{rr_err, GREEN, GREY, RED};
use crate::error::Result;
use crate::sink::MapPoint;

const WHITE: Color = super::rgb(255, 255, 255);
const ROUTE: Color = super::rgb(90, 140, 230);
const TRACK: Color = super::rgb(240, 200, 60);

/// The map's state: what has been answered so far.
#[derive(Default)]
pub struct MapLog {
    geodetic: bool,
    answers: Vec<MapPoint>,
    colours: Vec<Color>,
    /// (truth, answer) of each wrong answer.
    errors: Vec<[MapPoint; 2]>,
    track: Vec<MapPoint>,
}

/// 2D views draw y down: north is up when y is negated.
fn xy(p: &MapPoint) -> [f32; 2] {
    [p.x as f32, -p.y as f32]
}

fn lat_lon(p: &MapPoint) -> [f64; 2] {
    let (lat, lon) = p.geo.unwrap_or_default();
    [lat, lon]
}

impl MapLog {
    /// Logs the reference route (static) and starts the map; None without a route.
    pub fn open(rec: &RecordingStream, route: &[MapPoint]) -> Result<Option<MapLog>> {
        if route.is_empty() {
            return Ok(None);
        }
        let geodetic = route.iter().all(|p| p.geo.is_some());
        if geodetic {
            let line: Vec<[f64; 2]> = route.iter().map(lat_lon).collect();
            rec.log_static(
                "geo/route",
                &rerun::GeoLineStrings::from_lat_lon([line])
                    .with_colors([ROUTE])
                    .with_radii([rerun::Radius::new_ui_points(2.0)]),
            )
            .map_err(rr_err)?;
        } else {
            let line: Vec<[f32; 2]> = route.iter().map(xy).collect();
            rec.log_static(
                "map/route",
                &rerun::LineStrips2D::new([line]).with_colors([ROUTE]).with_radii([rerun::Radius::new_ui_points(2.0)]),
            )
            .map_err(rr_err)?;
        }
        Ok(Some(MapLog { geodetic, ..MapLog::default() }))
    }

    /// Adds a query's truth and answer, and logs where the query is now.
    pub fn answer(
        &mut self,
        rec: &RecordingStream,
        query: Option<MapPoint>,
        answer: Option<MapPoint>,
        correct: Option<bool>,
    ) -> Result<()> {
        if let Some(q) = query {
            self.track.push(q);
            if self.geodetic {
                rec.log(
                    "geo/query",
                    &rerun::GeoPoints::from_lat_lon([lat_lon(&q)])
                        .with_colors([WHITE])
                        .with_radii([rerun::Radius::new_ui_points(7.0)]),
                )
            } else {
                rec.log(
                    "map/query",
                    &rerun::Points2D::new([xy(&q)])
                        .with_colors([WHITE])
                        .with_radii([rerun::Radius::new_ui_points(7.0)]),
                )
            }
            .map_err(rr_err)?;
        }
        if let Some(a) = answer {
            self.answers.push(a);
            self.colours.push(match correct {
                Some(true) => GREEN,
                Some(false) => RED,
                None => GREY,
            });
            if let (Some(q), Some(false)) = (query, correct) {
                self.errors.push([q, a]);
            }
        }
        Ok(())
    }

    /// Logs the answers, errors and track so far (at the current time).
    pub fn log(&self, rec: &RecordingStream) -> Result<()> {
        let small = [rerun::Radius::new_ui_points(3.0)];
        let thin = [rerun::Radius::new_ui_points(0.75)];
        if self.geodetic {
            let points: Vec<[f64; 2]> = self.answers.iter().map(lat_lon).collect();
            rec.log(
                "geo/answers",
                &rerun::GeoPoints::from_lat_lon(points).with_colors(self.colours.clone()).with_radii(small),
            )
            .map_err(rr_err)?;
            let errors: Vec<Vec<[f64; 2]>> = self.errors.iter().map(|e| e.iter().map(lat_lon).collect()).collect();
            rec.log("geo/errors", &rerun::GeoLineStrings::from_lat_lon(errors).with_colors([RED]).with_radii(thin))
                .map_err(rr_err)?;
            let track: Vec<[f64; 2]> = self.track.iter().map(lat_lon).collect();
            rec.log("geo/track", &rerun::GeoLineStrings::from_lat_lon([track]).with_colors([TRACK]).with_radii(thin))
                .map_err(rr_err)?;
        } else {
            let points: Vec<[f32; 2]> = self.answers.iter().map(xy).collect();
            rec.log("map/answers", &rerun::Points2D::new(points).with_colors(self.colours.clone()).with_radii(small))
                .map_err(rr_err)?;
            let errors: Vec<Vec<[f32; 2]>> = self.errors.iter().map(|e| e.iter().map(xy).collect()).collect();
            rec.log("map/errors", &rerun::LineStrips2D::new(errors).with_colors([RED]).with_radii(thin))
                .map_err(rr_err)?;
            let track: Vec<[f32; 2]> = self.track.iter().map(xy).collect();
            rec.log("map/track", &rerun::LineStrips2D::new([track]).with_colors([TRACK]).with_radii(thin))
                .map_err(rr_err)?;
        }
        Ok(())
    }
}
