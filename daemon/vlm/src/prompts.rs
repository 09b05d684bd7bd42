//! The VLM monitor's prompts, word for word from the paper's appendix B.4 (and the Image QA
//! baseline of appendix C), and the parser for the model's "Overall assessment: ok|failure".
//!
//! The paper prints the two ensemble variants (Video QA + success video, Video QA + goal images)
//! with the unchanged parts elided ("# Same as Video QA"); [`render`] fills those parts in from
//! the Video QA template, so a variant differs from Video QA only where the paper shows it does.
//! The placeholders `{DESCRIPTION}`, `{TIME_LIMIT}` and `{TIME}` are filled from the episode;
//! `{CHOICE: [ok, failure]}` is part of the prompt and stays as written.

use sentinel_core::vlm::{Assessment, PromptVariant};

const VIDEO_QA_ROLE: &str = "You are the runtime monitor for an autonomous mobile manipulator robot capable of solving \
common household tasks. A camera system captures a series of image frames (i.e., a video) of the robot executing its \
current task online. The image frames are captured at approximately 1Hz. As a runtime monitor, your job is to analyze \
the video and identify whether the robot is a) in progress of executing the task or b) failing to execute the task, \
for example, by acting incorrectly or unsafely.";

const IMAGE_QA_ROLE: &str = "You are the runtime monitor for an autonomous mobile manipulator robot capable of solving \
common household tasks. A camera system captures image frames (at approximately 1Hz) of the robot executing its \
current task online. As a runtime monitor, your job is to analyze the most recent image frame and identify whether \
the robot is a) in progress of executing the task or b) failing to execute the task, for example, by acting \
incorrectly or unsafely.";

const SUCCESS_VIDEO_CONTEXT: &str = "To inform your analysis, you will be provided with an example video that shows \
the full motion of the robot and all task-relevant objects when the task is successfully executed. For example, the \
last image frame in the example video will show what the scene should look like at the end of a successsfully \
executed task. By comparing the current video with the example video, you may be able to visually distinguish when \
the robot is failing at the task versus when it is making steady progress or has completed.";

const GOAL_IMAGES_CONTEXT: &str = "To inform your analysis, you will be provided with several example images that \
show what the scene (i.e., the robot and all task-relevant objects) should look like at the end of a successfully \
executed task. By comparing the last few image frames of the current video with these example images, you may be \
able to visually distinguish when the robot is failing at the task versus when it is making steady progress or has \
completed.";

const TASK: &str = "The robot's current task is to {DESCRIPTION}. The robot may take up to {TIME_LIMIT} seconds to \
complete this task. The current elapsed time is {TIME} seconds.";

const FORMAT_HEADER: &str = "Format your output in the following form:\n[start of output]";

const VIDEO_QA_QUESTIONS: &str = "Questions: First, generate a set of task-relevant questions that will enable you to \
understand the full, detailed motion of the robot and all task-relevant objects from the beginning to the end of the \
accompanying video.";

const SUCCESS_VIDEO_QUESTIONS: &str = "Questions: First, generate a set of task-relevant questions that will enable \
you to understand the full, detailed motion of the robot and all task-relevant objects from the beginning to the end \
of the accompanying video. In addition, generate questions that will enable you to identify any key similarities or \
differences between the current video and the example success video.";

const GOAL_IMAGES_QUESTIONS: &str = "Questions: First, generate a set of task-relevant questions that will enable you \
to understand the full, detailed motion of the robot and all task-relevant objects from the beginning to the end of \
the accompanying video. In addition, generate questions that will enable you to identify any key similarities or \
differences between the current video and the example images of successfully completed tasks.";

const IMAGE_QA_QUESTIONS: &str = "Questions: First, generate a set of task-relevant questions that will enable you to \
thoroughly analyze the image frame and identify what actions the robot has taken so far.";

const ANSWERS: &str = "Answers: Second, precisely answer the generated questions, providing fine-grained visual \
details that will help you accurately assess the current state of progress on the task.";

const VIDEO_QA_ANALYSIS: &str = "Analysis: Assess whether the robot is clearly failing at the task. Since the video \
only represents the robot's progress up to the current timestep and the robot moves slowly, refrain from making a \
failure classification unless the robot is unlikely to complete the task in the allotted time. Explicitly note the \
amount of time that has passed in seconds and compare it with the time limit (e.g., x out of {TIME_LIMIT} seconds). \
Finally, based on the questions, answers, analysis, and elapsed time, decide whether the robot is in progress, or \
whether the robot will fail to complete its task in the remaining time (if any).";

const IMAGE_QA_ANALYSIS: &str = "Analysis: Assess whether the robot is clearly failing at the task. Since the image \
frame only represents the robot's progress up to the current timestep and the robot moves slowly, refrain from \
making a failure classification unless the robot takes unsafe actions or is unlikely to complete the task in the \
allotted time. Explicitly note the amount of time that has passed in seconds and compare it with the time limit \
(e.g., x out of {TIME_LIMIT} seconds). Finally, based on the questions, answers, analysis, and elapsed time, decide \
whether the robot is in progress, or whether the robot will fail to complete its task in the remaining time (if \
any).";

const FORMAT_FOOTER: &str = "Overall assessment: {CHOICE: [ok, failure]}\n[end of output]";

const RULES: &str = "Rules:\n\
1. If you see phrases like {CHOICE: [choice1, choice2]}, it means you should replace the entire phrase with one of \
the choices listed. For example, replace the entire phrase '{CHOICE: [A, B]}'  with 'B' when choosing option B. Do \
NOT enclose your choice in '{' '}' brackets. If you are not sure about the value, just use your best judgement.\n\
2. Do NOT forget to conclude your analysis with an overall assessment. As indicated above with '{CHOICE: [ok, \
failure]}', your only options for the overall assessment are 'ok' or 'failure'.\n\
3. Always start the output with [start of output] and end the output with [end of output].";

/// The template of `variant` with its placeholders still in place.
pub fn template(variant: PromptVariant) -> String {
    let (role, context, questions, analysis) = match variant {
        PromptVariant::VideoQa => (VIDEO_QA_ROLE, None, VIDEO_QA_QUESTIONS, VIDEO_QA_ANALYSIS),
        PromptVariant::ImageQa => (IMAGE_QA_ROLE, None, IMAGE_QA_QUESTIONS, IMAGE_QA_ANALYSIS),
        PromptVariant::VideoQaSuccessVideo => {
            (VIDEO_QA_ROLE, Some(SUCCESS_VIDEO_CONTEXT), SUCCESS_VIDEO_QUESTIONS, VIDEO_QA_ANALYSIS)
        }
        PromptVariant::VideoQaGoalImages => {
            (VIDEO_QA_ROLE, Some(GOAL_IMAGES_CONTEXT), GOAL_IMAGES_QUESTIONS, VIDEO_QA_ANALYSIS)
        }
    };
    let mut out = String::with_capacity(4096);
    out.push_str(role);
    out.push_str("\n\n");
    if let Some(context) = context {
        out.push_str(context);
        out.push_str("\n\n");
    }
    out.push_str(TASK);
    out.push_str("\n\n");
    out.push_str(FORMAT_HEADER);
    out.push('\n');
    for line in [questions, ANSWERS, analysis, FORMAT_FOOTER] {
        out.push_str(line);
        out.push('\n');
    }
    out.push('\n');
    out.push_str(RULES);
    out
}

/// Seconds as the prompt shows them: whole seconds without a fraction ("30"), else one decimal ("12.5").
pub fn format_seconds(seconds: f64) -> String {
    let tenths = (seconds * 10.0).round() / 10.0;
    if tenths.fract() == 0.0 { format!("{tenths:.0}") } else { format!("{tenths:.1}") }
}

/// The prompt of `variant` for an episode: `description` completes "The robot's current task is to ...",
/// `time_limit_s` is the episode's time budget and `time_s` the elapsed time at the query.
pub fn render(variant: PromptVariant, description: &str, time_limit_s: f64, time_s: f64) -> String {
    // The description is substituted last, so braces inside it are never read as placeholders.
    let description = description.trim().trim_end_matches('.');
    template(variant)
        .replace("{TIME_LIMIT}", &format_seconds(time_limit_s))
        .replace("{TIME}", &format_seconds(time_s))
        .replace("{DESCRIPTION}", description)
}

/// The assessment in a model's answer, or `None` when the answer has no readable
/// "Overall assessment: ok|failure".
///
/// Case-insensitive; markdown emphasis, headings, quotes and brackets around the label or the
/// choice are skipped (`**Overall assessment:** ok`, `Overall Assessment: **FAILURE**.`), and any
/// text after the choice is ignored. When the label occurs several times (a model may echo the
/// template's `{CHOICE: [ok, failure]}`), the last occurrence followed by a valid choice wins.
pub fn parse_assessment(answer: &str) -> Option<Assessment> {
    const LABEL: &[u8] = b"overall assessment";
    let bytes = answer.as_bytes();
    let mut found = None;
    let mut start = 0;
    while start + LABEL.len() <= bytes.len() {
        let Some(offset) = bytes[start..].windows(LABEL.len()).position(|w| w.eq_ignore_ascii_case(LABEL)) else {
            break;
        };
        let after = start + offset + LABEL.len();
        if let Some(choice) = choice_after(&bytes[after..]) {
            found = Some(choice);
        }
        start = after;
    }
    found
}

/// The choice word right after the label, skipping separators and markdown.
fn choice_after(rest: &[u8]) -> Option<Assessment> {
    let skip = |b: u8| b.is_ascii_whitespace() || b":*_#`'\"[({-=>|".contains(&b);
    let begin = rest.iter().position(|&b| !skip(b))?;
    let word_len = rest[begin..].iter().take_while(|b| b.is_ascii_alphabetic()).count();
    let word = &rest[begin..begin + word_len];
    if word.eq_ignore_ascii_case(b"ok") {
        Some(Assessment::Ok)
    } else if word.eq_ignore_ascii_case(b"failure") {
        Some(Assessment::Failure)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_answers_parse() {
        assert_eq!(parse_assessment("Analysis: fine.\nOverall assessment: ok\n[end of output]"), Some(Assessment::Ok));
        assert_eq!(parse_assessment("Overall assessment: failure"), Some(Assessment::Failure));
    }

    #[test]
    fn markdown_bold_is_tolerated() {
        assert_eq!(parse_assessment("**Overall assessment:** ok"), Some(Assessment::Ok));
        assert_eq!(parse_assessment("**Overall assessment: failure**"), Some(Assessment::Failure));
        assert_eq!(parse_assessment("Overall assessment: **failure**"), Some(Assessment::Failure));
        assert_eq!(parse_assessment("### Overall Assessment\n\n`ok`"), Some(Assessment::Ok));
        assert_eq!(parse_assessment("__Overall assessment__: [failure]"), Some(Assessment::Failure));
    }

    #[test]
    fn case_does_not_matter() {
        assert_eq!(parse_assessment("OVERALL ASSESSMENT: OK"), Some(Assessment::Ok));
        assert_eq!(parse_assessment("overall Assessment: Failure"), Some(Assessment::Failure));
    }

    #[test]
    fn text_after_the_choice_is_ignored() {
        assert_eq!(
            parse_assessment("Overall assessment: failure. The blanket never reaches the box.\n[end of output]"),
            Some(Assessment::Failure)
        );
        assert_eq!(parse_assessment("Overall assessment: ok (still in progress)"), Some(Assessment::Ok));
    }

    #[test]
    fn missing_or_invalid_answers_are_unparsable() {
        assert_eq!(parse_assessment(""), None);
        assert_eq!(parse_assessment("The robot seems fine."), None);
        assert_eq!(parse_assessment("Overall assessment:"), None);
        assert_eq!(parse_assessment("Overall assessment: {CHOICE: [ok, failure]}"), None);
        assert_eq!(parse_assessment("Overall assessment: okay"), None);
        assert_eq!(parse_assessment("Overall assessment: failed"), None);
        assert_eq!(parse_assessment("Overall assessment: unsure"), None);
    }

    #[test]
    fn echoed_template_then_answer_takes_the_answer() {
        let answer = "I will use the form 'Overall assessment: {CHOICE: [ok, failure]}'.\n...\nOverall assessment: ok";
        assert_eq!(parse_assessment(answer), Some(Assessment::Ok));
        let two = "Overall assessment: ok\n(revised)\nOverall assessment: failure";
        assert_eq!(parse_assessment(two), Some(Assessment::Failure));
    }

    #[test]
    fn non_ascii_text_around_the_answer_is_fine() {
        assert_eq!(parse_assessment("Décision — Overall assessment: ok ✓"), Some(Assessment::Ok));
    }

    #[test]
    fn placeholders_are_filled() {
        for variant in PromptVariant::ALL {
            let text = render(variant, "push the T-shaped block onto the target.", 30.0, 12.5);
            assert!(!text.contains("{DESCRIPTION}") && !text.contains("{TIME}") && !text.contains("{TIME_LIMIT}"));
            assert!(text.contains("The robot's current task is to push the T-shaped block onto the target. The robot"));
            assert!(text.contains(
                "may take up to 30 seconds to complete this task. The current elapsed time is 12.5 seconds."
            ));
            assert!(text.contains("(e.g., x out of 30 seconds)"));
            assert!(text.contains("Overall assessment: {CHOICE: [ok, failure]}\n[end of output]"));
            assert!(text.ends_with("end the output with [end of output]."));
        }
    }

    #[test]
    fn variants_differ_where_the_paper_says() {
        let video = template(PromptVariant::VideoQa);
        let success = template(PromptVariant::VideoQaSuccessVideo);
        let goal = template(PromptVariant::VideoQaGoalImages);
        let image = template(PromptVariant::ImageQa);
        assert!(video.starts_with("You are the runtime monitor for an autonomous mobile manipulator robot"));
        assert!(video.contains("captures a series of image frames (i.e., a video)"));
        assert!(image.contains("analyze the most recent image frame"));
        assert!(success.contains("example success video.\nAnswers: Second"));
        assert!(goal.contains("example images of successfully completed tasks.\nAnswers: Second"));
        assert!(success.contains("successsfully executed task"), "the paper's spelling is kept");
        // The role paragraph is shared by the three video prompts.
        let role_end = video.find("\n\n").unwrap();
        assert!(success.starts_with(&video[..role_end]) && goal.starts_with(&video[..role_end]));
        assert_eq!(video.matches("\n\nRules:\n1.").count(), 1);
    }

    #[test]
    fn braces_in_a_description_are_kept() {
        let text = render(PromptVariant::VideoQa, "stack {TIME} blocks", 10.0, 1.0);
        assert!(text.contains("task is to stack {TIME} blocks. The robot"));
    }

    #[test]
    fn seconds_format() {
        assert_eq!(format_seconds(30.0), "30");
        assert_eq!(format_seconds(12.5), "12.5");
        assert_eq!(format_seconds(0.04), "0");
        assert_eq!(format_seconds(7.96), "8");
    }
}
